"""The in-process engine: the whole co-simulation in one loop, one process, same numbers.

Each tick k does exactly what the distributed system does, in the same order:

1. the topology timeline gives the link state of tick k;
2. every follower i evaluates its controller on its local view of the tick-k snapshot
   (Jacobi: nobody sees anybody's tick-k control); with a delay model, neighbour j's state
   and the leader's reference are those of tick max(k - d_ij(k), 0) (:mod:`.delay`);
3. the world applies faults and limits and integrates every unicycle exactly over dt.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from .agent import FollowerController
from .delay import delay_links
from .kinematics import Limits, apply_limits, step_unicycles
from .references import leader_trajectory
from .replay import FaultHistory
from .resume import Outage, ResumePoint, ResumeRefused, inject_outage, replay_timeline
from .topology import TopologyTimeline
from .trace import Diverged, Trace
from .views import Pose, leader_input, neighbour_inputs, neighbour_links

if TYPE_CHECKING:
    from .scenario import Scenario

_Row = TypeVar("_Row")


def _of_robot(rows: Sequence[_Row], j: int) -> _Row:
    """Robot j's entry of a per-robot list (ids are 1-based)."""
    return rows[j - 1]


def initial_poses(sc: Scenario) -> np.ndarray:
    return np.array([r.pose for r in sc.robots], dtype=np.float64)


def follower_controllers(sc: Scenario) -> list[FollowerController]:
    return [FollowerController(sc.agent_config(i)) for i in range(1, sc.n + 1)]


def world_apply(commanded: np.ndarray, previous: np.ndarray, alive: np.ndarray, limits: Limits, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The world's policy on one tick's commands: dead or missing robots stop (v = omega = 0),
    then actuator limits. Returns (applied, clipped mask). Shared by world process and engine."""
    cmd = np.where(np.isnan(commanded) | ~alive[:, None], 0.0, commanded)
    return apply_limits(cmd, previous, limits, dt)


def run_inproc(sc: Scenario, progress: Callable[[int], None] | None = None, stop: Callable[[], bool] | None = None, *,
               start: ResumePoint | None = None, outages: Sequence[Outage] = (), history: FaultHistory | None = None) -> Trace:
    """The run of ``sc``, from tick 0 or from ``start`` (then the trace holds ticks start.k .. K,
    its index 0 being tick start.k; events keep their absolute ticks). ``progress(k)`` after each
    tick; ``stop()`` is asked before each tick, and a True ends the run there with the ticks done
    so far (an interrupted run). ``outages`` are injected at their start ticks as the world
    injects commands (they must start at or after the first tick). ``history``: a
    co-simulation's recorded links and robot outages, replayed instead of the timeline
    (:mod:`.replay`; from tick 0, without a delay model)."""
    n, ticks, dt = sc.n, sc.ticks, sc.dt
    k0 = 0 if start is None else start.k
    if history is not None:
        if start is not None or outages or sc.topology.delay is not None:
            raise ResumeRefused("a fault history is replayed from tick 0, without injected outages or a delay model")
        history.check(n, len(sc.edge_list), ticks)
    planned: dict[int, list[Outage]] = {}
    for o in outages:
        if o.start < k0:
            raise ResumeRefused(f"an outage starts at tick {o.start}, before the first tick {k0}")
        planned.setdefault(o.start, []).append(o)
    ref = leader_trajectory(sc)
    timeline = TopologyTimeline(sc.topology, n, dt, sc.seed)
    edges = timeline.edges
    links = {i: neighbour_links(edges, i) for i in range(1, n + 1)}
    ctrls = follower_controllers(sc)
    rows = ticks - k0
    poses = np.empty((rows + 1, n, 3))
    commanded = np.empty((rows, n, 2))
    applied = np.empty((rows, n, 2))
    edge_up = np.empty((rows, len(edges)), dtype=bool)
    pin_up = np.empty((rows, n), dtype=bool)
    events: list[dict[str, Any]] = []
    delayed = timeline.delay is not None
    if start is not None and delayed:
        raise ResumeRefused("a run with a delay model cannot resume: the states in flight are not in the log")
    if start is None:
        poses[0] = initial_poses(sc)
        alive = np.ones(n, dtype=bool)
        previous = np.zeros((n, 2))
    else:
        replay_timeline(timeline, k0, start.outages)
        poses[0] = start.poses
        alive = np.array(start.alive, dtype=bool)
        previous = np.array(start.previous, dtype=np.float64)
        if start.hats is not None:
            for c, h in zip(ctrls, start.hats):
                c.u0_hat = h
    alive_t = tuple(bool(a) for a in alive)
    delay = np.zeros((rows, len(edges) * 2 + n), dtype=np.int64) if delayed else None
    position = {link: p for p, link in enumerate(delay_links(edges, n))}
    depth = 1 if timeline.delay is None else timeline.delay.model.max_ticks + 1
    snaps: list[list[Any]] = [[]] * depth  # tick t's poses in slot t % depth (the last depth ticks)
    hat_rows: list[list[tuple[float, float]]] = [[]] * depth
    k = k0
    try:
        for k in range(k0, ticks):
            r = k - k0
            if stop is not None and stop():
                return Trace(dt=dt, poses=poses[:r + 1], commanded=commanded[:r], applied=applied[:r], leader=ref[k0:k + 1],
                             edge_up=edge_up[:r], pin_up=pin_up[:r], events=events, delay=None if delay is None else delay[:r])
            if history is None:
                for o in planned.get(k, ()):
                    inject_outage(timeline, o)
                state = timeline.advance()
                if timeline.change is not None:
                    events.append(timeline.change)
            else:
                state = history.link_state(k, timeline.segment_at(k))
                alive, alive_t = history.moving(k, n), history.seen(k, n)
                for i in history.rejoining(k):
                    ctrls[i - 1] = FollowerController(sc.agent_config(i))
                    ctrls[i - 1].u0_hat = history.seeds.get((i, k), ctrls[i - 1].u0_hat)
            edge_w, pin_w = timeline.weights(state.segment)
            snap: list[Pose] = [(float(p[0]), float(p[1]), float(p[2])) for p in poses[r]]
            hats = [c.u0_hat for c in ctrls]  # estimates of tick k-1 (Jacobi)
            pose_of, hat_of = partial(_of_robot, snap), partial(_of_robot, hats)  # bound to this tick's lists
            row = ref[k]
            u0 = sc.formation.leader((row[0], row[1], row[2]), (row[3], row[4]))[1]
            if delay is not None and state.delay is not None:
                delay[r] = state.delay
                snaps[k % depth] = snap
                hat_rows[k % depth] = hats
            for i in range(1, n + 1):
                if history is not None and not alive[i - 1]:
                    commanded[r, i - 1] = (np.nan, np.nan)  # out: the world takes no control of it
                    continue
                if state.delay is None:
                    nbs = neighbour_inputs(i, links[i], state, edge_w, alive_t, pose_of, hat_of)
                    lead = leader_input(i, state, pin_w, row)
                else:
                    d = state.delay
                    slot = {j: max(k - d[position[(i, j)]], 0) % depth for _idx, j in links[i]}  # slot of the tick of j's state i uses
                    heard_pose = {j: snaps[s][j - 1] for j, s in slot.items()}
                    heard_hat = {j: hat_rows[s][j - 1] for j, s in slot.items()}
                    nbs = neighbour_inputs(i, links[i], state, edge_w, alive_t, heard_pose.get, heard_hat.get)
                    lead = leader_input(i, state, pin_w, ref[max(k - d[position[(i, 0)]], 0)])
                out = ctrls[i - 1].step(snap[i - 1], nbs, lead, u0)
                commanded[r, i - 1] = (out.v, out.omega)
            edge_up[r] = state.edge_up
            pin_up[r] = state.pin_up
            app, clipped = world_apply(commanded[r], previous, alive, sc.limits, dt)
            for idx in np.nonzero(clipped)[0]:
                events.append({"k": k, "type": "clip", "robot": int(idx) + 1})
            applied[r] = app
            previous = app
            poses[r + 1] = step_unicycles(poses[r], app, dt)
            if progress is not None:
                progress(k + 1)
    except OverflowError as exc:  # math.pow and friends raise where numpy would give inf
        raise Diverged(k, dt, f"a value overflowed ({exc.args[-1] if exc.args else exc})") from None
    return Trace(dt=dt, poses=poses, commanded=commanded, applied=applied, leader=ref[k0:], edge_up=edge_up, pin_up=pin_up,
                 events=events, delay=delay)
