"""The world process: integrates every unicycle in lockstep; the tick master.

The lockstep loop, tick k:

1. apply injected link commands that arrived before this tick (they take effect now);
2. the topology timeline gives the link state of tick k; publish ``clock`` (k, segment,
   links up, robots alive) and every robot's ``state`` (k, pose);
3. wait for every live robot's ``control`` tagged k, until the tick deadline and never
   longer. A message tagged with another tick is rejected and counted. A robot whose
   liveliness token disappears (process gone) or that misses the deadline (stalled) is
   marked dead for the rest of the run: it stops (v = omega = 0), the fault is published;
4. apply the policy and the actuator limits, integrate with the exact step, publish
   ``applied`` (k, what was integrated) and go to k+1.

After the last tick it publishes the final states and ``done`` with the trajectory hash.
If the leader's or the recorder's process disappears the run is aborted.
"""

from __future__ import annotations

import hashlib
import time

import numpy as np

from chatterfree.consensus.engine import initial_poses, world_apply
from chatterfree.consensus.kinematics import step_unicycles
from chatterfree.consensus.topology import LinkEvent, TopologyTimeline
from chatterfree.orchestrator import errors
from chatterfree.orchestrator.roles import fetch_run_config
from chatterfree.transport import keys, wire
from chatterfree.transport.bus import DELETE, PUT


class Rejections(dict):
    def count(self, reason: str) -> None:
        self[reason] = self.get(reason, 0) + 1


def run_world(args, bus, stop) -> int:
    run = args.run
    sc, record = fetch_run_config(bus, run, args.startup_timeout)
    n, dt, ticks = sc.n, sc.dt, sc.ticks
    bus.subscribe(f"{keys.prefix(run)}/control/*", "control")
    bus.subscribe(keys.inject(run), "inject")
    bus.watch_liveliness(f"{keys.prefix(run)}/alive/**", "alive", history=True)
    bus.declare_token(keys.alive(run, "world", 0))
    expected = {keys.alive(run, "follower", i) for i in range(1, n + 1)} | {keys.alive(run, "leader", 0)}
    if record:
        expected.add(keys.alive(run, "record", 0))
    rejected = Rejections()
    present: set[str] = set()
    deadline = time.monotonic() + args.startup_timeout
    while not expected <= present:
        if stop:
            return errors.INTERRUPTED
        left = deadline - time.monotonic()
        if left <= 0:
            missing = sorted(keys.strip_prefix(run, k) for k in expected - present)
            publish_event(bus, run, 0, "startup_timeout", "error", {"missing": missing})
            bus.put(keys.done(run), wire.encode(wire.done_msg(0, "0" * 64, "startup_timeout")))
            print(f"world: start-up timed out after {args.startup_timeout:g} s; never came: {', '.join(missing)}", flush=True)
            return errors.ABORTED
        item = bus.get(min(left, 0.2))
        if item is not None and item.tag == "alive":
            (present.add if item.payload == PUT else present.discard)(item.key)

    timeline = TopologyTimeline(sc.topology, n, dt, sc.seed)
    poses = initial_poses(sc)
    sha = hashlib.sha256()
    alive = np.ones(n, dtype=bool)
    previous = np.zeros((n, 2))
    pending_inject: list[dict] = []
    p_clock, p_applied = keys.clock(run), keys.applied(run)
    p_state = [keys.state(run, i) for i in range(1, n + 1)]
    follower_key = {keys.alive(run, "follower", i): i for i in range(1, n + 1)}
    core_keys = {keys.alive(run, "leader", 0): "leader"}
    if record:
        core_keys[keys.alive(run, "record", 0)] = "recorder"
    abort: str | None = None
    backlog: list = []  # controls that arrived between ticks, judged at the next tick
    t_start = time.perf_counter()
    k = 0

    def mark_dead(i: int, k: int, cause: str) -> None:
        if alive[i - 1]:
            alive[i - 1] = False
            publish_event(bus, run, k, "fault", "error", {"robot": i, "tick": k, "cause": cause})

    def handle_alive(item, k: int) -> None:
        nonlocal abort
        if item.payload != DELETE:
            return
        if item.key in follower_key:
            mark_dead(follower_key[item.key], k, "process_exited")
        elif item.key in core_keys:
            # A signal to the whole run (Ctrl-C, or the orchestrator's death) reaches every
            # process at once; a peer that exits first must not mask it as a lost process.
            settle = time.monotonic() + 0.3
            while not stop and time.monotonic() < settle:
                time.sleep(0.01)
            abort = "interrupted" if stop else f"{core_keys[item.key]}_lost"

    while k < ticks:
        if stop:
            abort = "interrupted"
        if abort:
            break
        for cmd in pending_inject:
            apply_inject(timeline, cmd, k, sc, bus, run)
        pending_inject.clear()
        state = timeline.advance()
        if timeline.change is not None:
            ch = dict(timeline.change)
            publish_event(bus, run, k, ch.pop("type"), "info", {key: v for key, v in ch.items() if key != "k"})
        t = k * dt
        bus.put(p_clock, wire.encode(wire.clock_msg(k, t, state.edge_up, state.pin_up, alive, state.segment)))
        for i in range(n):
            bus.put(p_state[i], wire.encode(wire.state_msg(k, i + 1, poses[i])))
        sha.update(np.ascontiguousarray(poses, dtype="<f8").tobytes())
        commanded = np.full((n, 2), np.nan)
        waiting = {i for i in range(1, n + 1) if alive[i - 1]}
        tick_deadline = time.monotonic() + args.deadline
        while waiting and not abort:
            left = tick_deadline - time.monotonic()
            if left <= 0:
                for i in sorted(waiting):
                    mark_dead(i, k, "deadline")
                break
            item = backlog.pop(0) if backlog else bus.get(left)
            if item is None:
                continue
            if item.tag == "alive":
                handle_alive(item, k)
                waiting = {i for i in waiting if alive[i - 1]}
            elif item.tag == "inject":
                take_inject(item.payload, pending_inject, rejected, bus, run, k, n)
            else:
                try:
                    msg = wire.decode(item.payload, "control", robots=n)
                except wire.WireError as exc:
                    rejected.count(exc.reason)
                    continue
                i = msg["id"]
                if item.key != p_state[i - 1].replace("/state/", "/control/"):
                    rejected.count("id_key_mismatch")
                elif msg["k"] < k:
                    rejected.count("stale_tick")
                elif msg["k"] > k:
                    rejected.count("future_tick")
                elif not alive[i - 1]:
                    rejected.count("dead_robot")
                elif i not in waiting:
                    rejected.count("duplicate")
                else:
                    commanded[i - 1] = msg["u"]
                    waiting.discard(i)
        if abort:
            break
        applied, clipped = world_apply(commanded, previous, alive, sc.limits, dt)
        for idx in np.nonzero(clipped)[0]:
            publish_event(bus, run, k, "clip", "warn", {"robot": int(idx) + 1})
        cmd_list = [None if np.isnan(c[0]) else c for c in commanded]
        bus.put(p_applied, wire.encode(wire.applied_msg(k, applied, cmd_list)))
        previous = applied
        poses = step_unicycles(poses, applied, dt)
        k += 1
        # drain liveliness changes and injections that arrived during the step
        while True:
            item = bus.get(0.0)
            if item is None:
                break
            if item.tag == "alive":
                handle_alive(item, k)
            elif item.tag == "inject":
                take_inject(item.payload, pending_inject, rejected, bus, run, k, n)
            else:
                backlog.append(item)
    wall = time.perf_counter() - t_start
    if not abort:
        for i in range(n):
            bus.put(p_state[i], wire.encode(wire.state_msg(k, i + 1, poses[i])))
        sha.update(np.ascontiguousarray(poses, dtype="<f8").tobytes())
    reason = abort or "completed"
    extra = {"wall_s": wall, "ticks": k, "ticks_per_s": k / wall if wall > 0 else 0.0, "dead": [i + 1 for i in range(n) if not alive[i]]}
    bus.put(keys.report(run, "world", 0), wire.encode(wire.report_msg("world", 0, rejected, extra)))
    bus.put(keys.done(run), wire.encode(wire.done_msg(k, sha.hexdigest(), reason)))
    time.sleep(0.2)  # let done reach everyone before the world's token goes
    if abort == "interrupted":
        return errors.INTERRUPTED
    if abort:
        print(f"world: run aborted at tick {k}: {abort}", flush=True)
        return errors.ABORTED
    return errors.OK


def take_inject(payload: bytes, pending: list, rejected, bus, run: str, k: int, n: int) -> None:
    """Queue a valid injection for the next tick; refuse an invalid one with its reason."""
    try:
        pending.append(wire.decode(payload, "inject", robots=n))
    except wire.WireError as exc:
        rejected.count(exc.reason)
        publish_event(bus, run, k, "inject_refused", "warn", {"reason": str(exc)})


def publish_event(bus, run: str, k: int, type_: str, level: str, detail: dict) -> None:
    bus.put(keys.event(run), wire.encode(wire.event_msg(k, type_, level, detail)))


def apply_inject(timeline: TopologyTimeline, cmd: dict, k: int, sc, bus, run: str) -> None:
    """Schedule an injected outage from tick k (the first tick after it arrived), or refuse it."""
    op = cmd["op"]
    dur = cmd.get("duration")
    edge = tuple(cmd["edge"]) if "edge" in cmd else None
    robot = cmd.get("robot")
    reason = None
    if edge is not None and tuple(sorted(edge)) not in timeline.index:
        reason = f"edge {edge[0]}-{edge[1]} is not in the scenario's graph"
    elif op == "restore":
        reason = "restore is not supported; give --for to bound an outage"
    if reason is not None:
        publish_event(bus, run, k, "inject_refused", "warn", {"cmd_id": cmd["cmd_id"], "reason": reason})
        return
    ev = LinkEvent(op=op, start=0.0, end=dur, edge=edge, robot=robot)
    timeline.inject(k, ev)
    end_tick = None if dur is None else k + int(round(dur / sc.dt))
    detail = {"cmd_id": cmd["cmd_id"], "op": op, "from_tick": k, "to_tick": end_tick}
    if edge is not None:
        detail["edge"] = list(edge)
    if robot is not None:
        detail["robot"] = robot
    publish_event(bus, run, k, "inject", "warn", detail)
