"""A follower process: one robot's controller, knowing only what reaches it over Zenoh.

It subscribes to the clock, its own state, its neighbours' states (each by its own key,
never a wildcard), the leader's reference if it is ever pinned, the broadcast feed-forward
(broadcast mode) or its neighbours' shared estimates (estimated mode). Per tick k it waits
for the clock, then for the inputs the clock says are up, each until a deadline; a missing
input counts as a link down for that tick. It evaluates eq. (6) with the same core function
as the in-process engine and publishes its control tagged k.
"""

from __future__ import annotations

import time

from chatterfree.consensus.agent import FollowerController
from chatterfree.consensus.topology import LinkState, TopologyTimeline
from chatterfree.consensus.views import leader_input, neighbour_inputs, neighbour_links
from chatterfree.orchestrator import errors
from chatterfree.orchestrator.roles import fetch_run_config
from chatterfree.transport import keys, wire
from chatterfree.transport.bus import DELETE


def drain_for_done(bus, take, have_done, stop, timeout: float = 1.0) -> None:
    """The world's ``done`` and its liveliness DELETE travel on different callback threads;
    after the world is gone, look a little longer for ``done`` before deciding it never came."""
    end = time.monotonic() + timeout
    while not have_done() and not stop:
        left = end - time.monotonic()
        if left <= 0:
            return
        item = bus.get(left)
        if item is not None:
            take(item)


def run_follower(args, bus, stop) -> int:
    run, i = args.run, args.id
    sc, _record = fetch_run_config(bus, run, args.startup_timeout)
    n = sc.n
    if not 1 <= i <= n:
        from chatterfree.orchestrator.errors import UsageError

        raise UsageError(f"--id {i}: scenario {sc.name!r} has robots 1..{n}")
    timeline = TopologyTimeline(sc.topology, n, sc.dt, sc.seed)  # for segment weights only
    edges = timeline.edges
    links = neighbour_links(edges, i)
    nbrs = sorted({j for _idx, j in links})
    estimated = sc.feedforward == "estimated"
    pinned = sc.ever_pinned(i)
    ctrl = FollowerController(sc.agent_config(i))

    bus.subscribe(keys.clock(run), "clock")
    bus.subscribe(keys.done(run), "done")
    bus.subscribe(keys.state(run, i), "state")
    for j in nbrs:
        bus.subscribe(keys.state(run, j), "state")
        if estimated:
            bus.subscribe(keys.share(run, j), "share")
    if pinned:
        bus.subscribe(keys.leader(run), "leader")
    if not estimated:
        bus.subscribe(keys.feedforward(run), "feedforward")
    bus.watch_liveliness(keys.alive(run, "world", 0), "world")
    bus.declare_token(keys.alive(run, "follower", i))

    p_control, p_share = keys.control(run, i), keys.share(run, i)
    rejected: dict[str, int] = {}
    missing_inputs = 0
    clocks: dict[int, dict] = {}
    states: dict[tuple[int, int], tuple] = {}
    shares: dict[tuple[int, int], tuple] = {}
    leaders: dict[int, dict] = {}
    ffs: dict[int, tuple] = {}
    k = 0
    idle = max(30.0, 3 * args.deadline, args.startup_timeout)
    input_wait = 0.8 * args.deadline  # leaves the control time to reach the world before its deadline
    done = None
    world_gone = False
    kinds = {"clock": "clock", "state": "state", "share": "share", "leader": "leader", "feedforward": "feedforward", "done": "done"}

    def count(reason: str) -> None:
        rejected[reason] = rejected.get(reason, 0) + 1

    def take(item) -> None:
        nonlocal done, world_gone
        if item.tag == "world":
            world_gone = world_gone or item.payload == DELETE
            return
        try:
            msg = wire.decode(item.payload, kinds[item.tag], robots=n, edges=len(edges))
        except wire.WireError as exc:
            count(exc.reason)
            return
        tag = item.tag
        mk = msg["k"]
        if tag == "done":
            # the world's done carries its final tick, never below this follower's k - 1
            # nor beyond the scenario: anything else is a replay or a forgery
            if mk < k - 1:
                count("stale_tick")
            elif mk > sc.ticks:
                count("future_tick")
            else:
                done = msg
            return
        if mk < k:
            count("stale_tick")
            return
        # Legitimate messages never run ahead of this follower: nothing of tick k+1 exists
        # before it has sent its control for tick k, except the leader's reference, which
        # the leader sends one tick early. (Zenoh delivers each key on its own callback
        # thread, so the order across keys is not the publishing order.)
        horizon = k + (1 if tag in ("leader", "feedforward") else 0)
        if mk > horizon:
            count("future_tick")
            return
        if tag == "clock":
            if mk in clocks:
                count("duplicate")
                return
            clocks[mk] = msg
        elif tag == "state":
            if item.key != keys.state(run, msg["id"]):
                count("id_key_mismatch")
            elif (msg["id"], mk) in states:
                count("duplicate")
            else:
                states[(msg["id"], mk)] = tuple(msg["pose"])
        elif tag == "share":
            if item.key != keys.share(run, msg["id"]):
                count("id_key_mismatch")
            elif (msg["id"], mk) in shares:
                count("duplicate")
            else:
                shares[(msg["id"], mk)] = tuple(msg["u0_hat"])
        elif tag == "leader":
            if mk in leaders:
                count("duplicate")
            else:
                leaders[mk] = msg
        elif tag == "feedforward":
            if mk in ffs:
                count("duplicate")
            else:
                ffs[mk] = tuple(msg["u0"])

    def wait_until(pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while not pred():
            if done is not None or world_gone or stop:
                return False
            left = end - time.monotonic()
            if left <= 0:
                return False
            # short polls: a SIGTERM does not interrupt a blocking queue get, and with the
            # router gone (orchestrator killed) nothing else would wake us before `idle`
            item = bus.get(min(left, 0.25))
            if item is not None:
                take(item)
        return True

    while True:
        if not wait_until(lambda: k in clocks, idle):
            break
        # A follower that fell behind (stalled) is already dead for the world: it stays out,
        # its late controls are rejected by their tick tag, and it exits on done.
        k = max(clocks)
        clock = clocks[k]
        edge_up, pin_up, alive = clock["edges_up"], clock["pins_up"], clock["alive"]
        state = LinkState(segment=clock["segment"], edge_up=tuple(edge_up), pin_up=tuple(pin_up))
        if clock["segment"] >= len(timeline.seg_weights):
            rejected["bad_segment"] = rejected.get("bad_segment", 0) + 1
            del clocks[k]
            continue
        edge_w, pin_w = timeline.weights(clock["segment"])
        need_leader = pin_w[i - 1] > 0 and pin_up[i - 1]
        up_nbrs = [j for idx, j in links if edge_up[idx] and edge_w[idx] > 0 and alive[j - 1]]

        def ready() -> bool:
            if (i, k) not in states:
                return False
            if any((j, k) not in states for j in up_nbrs):
                return False
            if need_leader and k not in leaders:
                return False
            if not estimated and k not in ffs:
                return False
            if estimated and k > 0 and any((j, k - 1) not in shares for j in up_nbrs):
                return False
            return True

        if not wait_until(ready, input_wait):
            if done is not None or world_gone or stop:
                break
            missing_inputs += 1
            if (i, k) not in states:
                del clocks[k]
                continue  # without its own pose a robot cannot act; the world will time it out
        lead = leaders.get(k)
        row = None if lead is None else (*lead["pose"], *lead["vel"])
        nbs = neighbour_inputs(
            i, links, state, edge_w, tuple(alive),
            lambda j: states.get((j, k)),
            lambda j: (0.0, 0.0) if k == 0 else shares.get((j, k - 1)),
        )
        out = ctrl.step(states[(i, k)], nbs, leader_input(i, state, pin_w, row), ffs.get(k))
        if estimated:
            bus.put(p_share, wire.encode(wire.share_msg(k, i, out.u0_hat)))
        try:
            bus.put(p_control, wire.encode(wire.control_msg(k, i, (out.v, out.omega))))
        except ValueError:
            rejected["non_finite_control"] = rejected.get("non_finite_control", 0) + 1
        # forget everything older than this tick (shares of k are needed at k+1)
        for d in (clocks, leaders, ffs):
            for kk in [kk for kk in d if kk <= k]:
                del d[kk]
        for d in (states, shares):
            for key in [key for key in d if key[1] < k + (0 if d is shares else 1)]:
                del d[key]
        k += 1

    drain_for_done(bus, take, lambda: done is not None, stop)
    extra = {"missing_inputs": missing_inputs, "last_tick": k}
    bus.put(keys.report(run, "follower", i), wire.encode(wire.report_msg("follower", i, rejected, extra)))
    if stop:
        return errors.INTERRUPTED
    if done is None:
        return errors.ABORTED
    return errors.OK
