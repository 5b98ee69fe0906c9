"""The leader process: publishes the virtual leader's reference for every tick.

On clock(k) it publishes the reference of tick k+1 (and, at k = 0, of tick 0 too), so the
reference a pinned follower needs at tick k is already there when clock(k) arrives. The
full reference (pose, velocity) goes to ``leader`` (pinned followers subscribe); the
feed-forward u_0 in consensus coordinates goes to ``feedforward`` (every follower, eq. 29).
"""

from __future__ import annotations

import time

from chatterfree.consensus.references import leader_trajectory
from chatterfree.orchestrator import errors
from chatterfree.orchestrator.roles import fetch_run_config
from chatterfree.transport import keys, wire
from chatterfree.transport.bus import DELETE


def run_leader(args, bus, stop) -> int:
    run = args.run
    sc, _record = fetch_run_config(bus, run, args.startup_timeout)
    ref = leader_trajectory(sc)
    fm = sc.formation
    bus.subscribe(keys.clock(run), "clock")
    bus.subscribe(keys.done(run), "done")
    bus.watch_liveliness(keys.alive(run, "world", 0), "world")
    bus.declare_token(keys.alive(run, "leader", 0))
    p_leader, p_ff = keys.leader(run), keys.feedforward(run)
    rejected: dict[str, int] = {}
    sent = -1
    idle = max(30.0, 3 * args.deadline, args.startup_timeout)

    def publish(k: int) -> None:
        row = ref[k]
        pose, vel = (row[0], row[1], row[2]), (row[3], row[4])
        u0 = fm.leader(pose, vel)[1]
        bus.put(p_leader, wire.encode(wire.leader_msg(k, pose, vel, u0)))
        bus.put(p_ff, wire.encode(wire.feedforward_msg(k, u0)))

    done = False
    last_item = time.monotonic()
    while not stop and not done:
        # short polls, so that SIGTERM is seen even when nothing arrives (router gone)
        item = bus.get(0.25)
        if item is None:
            if time.monotonic() - last_item > idle:
                break
            continue
        last_item = time.monotonic()
        if item.tag == "world":
            if item.payload == DELETE:
                idle = 1.0  # look a little longer for done (it travels on another callback thread)
            continue
        try:
            msg = wire.decode(item.payload, item.tag, robots=sc.n, edges=len(sc.edge_list))
        except wire.WireError as exc:
            rejected[exc.reason] = rejected.get(exc.reason, 0) + 1
            continue
        k = msg["k"]
        if item.tag == "done":
            # a done of an old tick (replay) or beyond the scenario must not end the run
            if k < sent - 2 or k > sc.ticks:
                rejected["out_of_range_tick"] = rejected.get("out_of_range_tick", 0) + 1
                continue
            done = True
            break
        # clocks arrive in order, and clock(k) comes after this leader answered clock(k-1)
        # (sent = k): a clock beyond sent + 1 is forged and would make it skip references
        if k > sc.ticks or k < sent - 1 or k > sent + 1:
            rejected["out_of_range_tick"] = rejected.get("out_of_range_tick", 0) + 1
            continue
        for kk in range(max(sent + 1, k), min(k + 1, sc.ticks) + 1):
            publish(kk)
            sent = kk
    bus.put(keys.report(run, "leader", 0), wire.encode(wire.report_msg("leader", 0, rejected, {"sent": sent})))
    if stop:
        return errors.INTERRUPTED
    return errors.OK if done else errors.ABORTED
