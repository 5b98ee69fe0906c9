"""summary.json as a pure function of a scenario and a trace.

The in-process engine, the co-simulation's recorder and ``chatterfree summarize`` on an MCAP
log all call :func:`build_summary`; wall-time fields (``wall_s``, ``ticks_per_s``,
``processes``) are added by the caller and are the only ones that may differ. Its
``warnings`` (:func:`run_warnings`) are what every command prints after a run.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from .delay import delay_links, link_name
from .gains import bound_settling_time, decade_time, sampled_tail_rate
from .graph import m_matrix, unreachable_from_leader
from .metrics import (
    chattering,
    finite_or_none,
    formation_errors,
    min_obstacle_clearance,
    min_pairwise_distance,
    no_slip_residual,
    peaks,
    settling_time,
)
from .topology import connectivity_report
from .trace import Trace, trajectory_sha256

if TYPE_CHECKING:
    from .scenario import Scenario

WALL_FIELDS = ("wall_s", "ticks_per_s", "processes", "created_unix")


def consensus_disagreement(sc: Scenario, poses0: np.ndarray, leader0: np.ndarray) -> np.ndarray:
    """(n, 2) initial disagreement c_i(0) - c_0(0) in the formation's consensus coordinates."""
    fm = sc.formation
    c0, _ = fm.leader(tuple(leader0[:3]), tuple(leader0[3:5]))
    out = np.empty((sc.n, 2))
    for idx, r in enumerate(sc.robots):
        c = fm.coords(tuple(poses0[idx]), r.offset)
        d = [c[0] - c0[0], c[1] - c0[1]]
        if fm.wraps[0]:
            d[0] = (d[0] + math.pi) % (2 * math.pi) - math.pi
        out[idx] = d
    return out


def theory(sc: Scenario, poses0: np.ndarray, leader0: np.ndarray) -> dict[str, float | None]:
    """The settling-time bound per channel (gains.bound_settling_time), for the base graph
    (none for a user law): the bound of the continuous-time consensus loop, which a sampled
    run does not obey (it has a linear tail instead, :func:`sampled_tail`)."""
    if not sc.law.builtin:
        return {"u1": None, "u2": None, "consensus": None}
    m = m_matrix(sc.n, sc.base_edges, sc.base_pins)
    xi0 = consensus_disagreement(sc, poses0, leader0)
    out: dict[str, float | None] = {}
    for ch, (alpha, beta) in (("u1", sc.law.u1), ("u2", sc.law.u2)):
        col = 0 if ch == "u1" else 1
        try:
            b = bound_settling_time(sc.law.kind, alpha, beta, sc.law.gamma, m, xi0[:, col], sc.law.p, sc.law.q)
        except (ValueError, ZeroDivisionError, OverflowError):
            b = None
        out[ch] = b
    finite = [v for v in out.values() if v is not None]
    out["consensus"] = max(finite) if len(finite) == 2 else None
    return out


def sampled_tail(sc: Scenario, leader_omega: np.ndarray) -> dict[str, dict[str, float | None]]:
    """How fast a sampled run's disagreement shrinks near zero, per channel and for the slower
    one: ``{rate_per_s, decade_s}`` (gains.sampled_tail_rate on the base graph at the
    scenario's dt and discretisation; None for a user law or where there is no linear tail).

    In the chained formation the u2 channel also carries xi3, which no input drives: it decays
    like exp(-k0 |omega0| t), so that channel's tail is the slower of the two rates
    (``leader_omega``: the leader's turning rate over the run; its smallest magnitude counts).
    """
    none: dict[str, float | None] = {"rate_per_s": None, "decade_s": None}
    if not sc.law.builtin:
        return {"u1": dict(none), "u2": dict(none), "consensus": dict(none)}
    m = m_matrix(sc.n, sc.base_edges, sc.base_pins)
    rates: dict[str, float | None] = {}
    for ch, (alpha, beta) in (("u1", sc.law.u1), ("u2", sc.law.u2)):
        rates[ch] = sampled_tail_rate(sc.law.kind, alpha, beta, m, sc.dt, sc.law.discretisation)
    if sc.formation.kind == "chained" and rates["u2"] is not None:
        turning = np.abs(leader_omega[np.isfinite(leader_omega)])
        xi3 = sc.formation.k0 * float(turning.min()) if turning.size else None
        rates["u2"] = None if xi3 is None or xi3 <= 0 else min(rates["u2"], xi3)
    known = [r for r in rates.values() if r is not None]
    rates["consensus"] = min(known) if len(known) == 2 else None
    return {ch: {"rate_per_s": None if r is None or math.isinf(r) else r, "decade_s": decade_time(r)} for ch, r in rates.items()}


def _intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) runs of True in a 1-D bool array."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return [(int(a), int(b)) for a, b in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0])]


RUNS_KEPT = 100  # a summary lists at most this many runs of each kind (the totals count them all)


def tick_runs(mask: np.ndarray) -> dict[str, Any]:
    """A (ticks, n) bool array as runs of consecutive ticks per robot, robot by robot:
    ``{"count": total True, "runs": [{robot, from_tick, to_tick, count}], "runs_total": R}``
    with ``to_tick`` exclusive (as ``unreachable`` and ``outages``) and at most RUNS_KEPT runs
    listed, so that the summary's size grows with the number of faults, not their length."""
    runs = [{"robot": r + 1, "from_tick": a, "to_tick": b, "count": b - a}
            for r in range(mask.shape[1]) for a, b in _intervals(mask[:, r])]
    return {"count": int(mask.sum()), "runs": runs[:RUNS_KEPT], "runs_total": len(runs)}


def _planned_unreachable(sc: Scenario, trace: Trace) -> list[dict[str, Any]]:
    """Intervals in which a robot has no path to the leader under the planned topology."""
    changes = [e for e in trace.events if e.get("type") == "topology"]
    out: list[dict[str, Any]] = []
    if not changes:
        return out
    ticks = trace.ticks
    n = sc.n
    unreach = np.zeros((ticks, n), dtype=bool)
    for idx, ev in enumerate(changes):
        start = ev["k"]
        end = changes[idx + 1]["k"] if idx + 1 < len(changes) else ticks
        seg = sc.topology.segments[ev["segment"]].graph
        wmap = {tuple(sorted((i, j))): w for i, j, w in seg.edges}
        edges = [(i, j, wmap.get((i, j), 1.0)) for i, j in ev["edges_up"]]
        pins = [seg.pins[r] if (r + 1) in ev["pins_up"] else 0.0 for r in range(n)]
        for r in unreachable_from_leader(n, edges, pins):
            unreach[start:end, r - 1] = True
    for r in range(n):
        for s, e in _intervals(unreach[:, r]):
            out.append({"robot": r + 1, "from_tick": s, "to_tick": e, "from_s": s * sc.dt, "to_s": e * sc.dt})
    return out


def never_reachable(sc: Scenario, trace: Trace) -> list[int]:
    """Robots the leader's information cannot reach at any tick of the run.

    The union of every planned link state of the run (schedule, switching, scripted and
    injected events; random loss only removes links) still has no path from them to a pinned
    robot, so no sequence of graphs, joint connectivity included, can bring them in.
    """
    changes = [e for e in trace.events if e.get("type") == "topology" and e["k"] < trace.ticks]
    if not changes:
        return []
    edges = {tuple(sorted(e)) for ev in changes for e in ev["edges_up"]}
    pinned = {r for ev in changes for r in ev["pins_up"]}
    return unreachable_from_leader(sc.n, [(i, j, 1.0) for i, j in sorted(edges)], [1.0 if r in pinned else 0.0 for r in range(1, sc.n + 1)])


def _peak(applied: np.ndarray, col: int) -> tuple[float, int, int] | None:
    """(|value|, tick, robot id) of the largest applied |v| (col 0) or |omega| (col 1)."""
    if applied.shape[0] == 0 or applied.shape[1] == 0:
        return None
    mag = np.abs(applied[:, :, col])
    k, r = np.unravel_index(int(np.argmax(mag)), mag.shape)
    return float(mag[k, r]), int(k), int(r) + 1


def run_warnings(sc: Scenario, trace: Trace) -> list[str]:
    """What a user must hear about a run that its metrics alone do not say, one line each.

    * robots the leader can never reach (:func:`never_reachable`): they cannot converge;
    * a peak applied input beyond ``[analysis] v_plausible`` / ``omega_plausible``: the law's
      transient asks more than a wheeled robot can give.
    """
    out = []
    lost = never_reachable(sc, trace)
    if lost:
        who = ", ".join(map(str, lost))
        out.append(f"robot{'s' if len(lost) > 1 else ''} {who} cannot be reached from the leader at any time of the run "
                   f"(no path to a pinned robot in any graph of the run): {'they' if len(lost) > 1 else 'it'} cannot converge; "
                   "connect the graph ([graph] edges) or pin a robot of that part ([[robots]] pin)")
    over, bounds = [], []
    for col, name, unit, bound, key in ((0, "|v|", "m/s", sc.analysis.v_plausible, "v_plausible"),
                                        (1, "|omega|", "rad/s", sc.analysis.omega_plausible, "omega_plausible")):
        peak = _peak(trace.applied, col)
        if peak is not None and peak[0] > bound:
            over.append(f"{name} = {peak[0]:.3g} {unit} (robot {peak[2]}, t = {peak[1] * sc.dt:g} s)")
            bounds.append((f"{bound:.3g} {unit}", key))
    if over:
        out.append(f"peak {' and '.join(over)} exceed{'s' if len(over) == 1 else ''} the plausible "
                   f"{' and '.join(b for b, _ in bounds)} ([analysis] {', '.join(k for _, k in bounds)}): no wheeled robot "
                   "follows this transient; bound the inputs with [limits] v_max / omega_max, as the built-in paper-limits "
                   "does (chatterfree show paper-limits)")
    return out


def build_summary(sc: Scenario, trace: Trace, *, engine: str) -> dict[str, Any]:
    err = formation_errors(trace.poses, trace.leader, sc.offsets)
    tol = sc.analysis.settle_tol
    ts = settling_time(err, sc.dt, tol)
    chat = chattering(trace.applied, sc.dt, sc.analysis.steady_fraction)
    missed = tick_runs(np.isnan(trace.commanded[:, :, 0]))
    edges = sc.edge_list
    seg_of_tick = None
    dropped: dict[str, int] = {}
    changes = [e for e in trace.events if e.get("type") == "topology"]
    if trace.ticks:
        seg_of_tick = np.zeros(trace.ticks, dtype=int)
        for idx, ev in enumerate(changes):
            end = changes[idx + 1]["k"] if idx + 1 < len(changes) else trace.ticks
            seg_of_tick[ev["k"]:end] = ev["segment"]
        for e_idx, (i, j) in enumerate(edges):
            in_seg = np.array([any({i, j} == {a, b} for a, b, _ in sc.topology.segments[s].graph.edges) for s in range(len(sc.topology.segments))])
            present = in_seg[seg_of_tick]
            dropped[f"{i}-{j}"] = int((present & ~trace.edge_up[:, e_idx]).sum())
        for r in range(sc.n):
            pinned = np.array([sc.topology.segments[s].graph.pins[r] > 0 for s in range(len(sc.topology.segments))])
            present = pinned[seg_of_tick]
            if present.any():
                dropped[f"0-{r + 1}"] = int((present & ~trace.pin_up[:, r]).sum())
    unreachable = _planned_unreachable(sc, trace)
    per_robot = []
    final_err = err[-1]
    for r in range(sc.n):
        rid = r + 1
        final = finite_or_none(final_err[r])
        entry: dict[str, Any] = {"robot": rid, "final_error": final, "converged": None if final is None else final < tol}
        open_iv = [u for u in unreachable if u["robot"] == rid and u["to_tick"] == trace.ticks]
        if open_iv:
            entry["note"] = f"unreachable from leader since t = {open_iv[0]['from_s']:g} s"
        per_robot.append(entry)
    valid = ~np.isnan(trace.commanded[:, :, 0])
    clipped = (np.any(trace.commanded != trace.applied, axis=2) & valid).sum(axis=0) * sc.dt
    faults = [e for e in trace.events if e.get("type") == "fault"]
    rejected: dict[str, int] = {}
    for e in trace.events:
        if e.get("type") == "rejected":
            for reason, count in e.get("counts", {}).items():
                rejected[reason] = rejected.get(reason, 0) + int(count)
    known = bool(np.isfinite(trace.poses[0]).all() and np.isfinite(trace.leader[0]).all())
    th = theory(sc, trace.poses[0], trace.leader[0]) if known else {"u1": None, "u2": None, "consensus": None}
    summary = {
        "scenario": sc.name,
        "engine": engine,
        "robots": sc.n,
        "ticks": trace.ticks,
        "dt": sc.dt,
        "duration": sc.duration,
        "law": sc.law.kind,
        "discretisation": "sampled" if sc.law.user is not None and sc.law.user.has_sampled else sc.law.discretisation,
        "gamma": sc.law.gamma if sc.law.builtin else None,
        **({"law_entry": sc.law.user.entry} if sc.law.user is not None else {}),
        "formation": sc.formation.kind,
        "feedforward": sc.feedforward,
        "final_formation_error": finite_or_none(final_err.max()) if final_err.size else None,
        "settle_tol": tol,
        "settling_time": ts,
        "settling_bound": th,
        "sampled_tail": sampled_tail(sc, trace.leader[:, 4]),
        "tv_per_s": chat["tv_per_s"],
        "tv_per_s_per_robot": chat["tv_per_s_per_robot"],
        "hf_power_share": chat["hf_power_share"],
        "steady_window_s": chat["steady_window_s"],
        **peaks(trace.applied),
        "no_slip_residual": finite_or_none(no_slip_residual(trace.poses, sc.dt)) if trace.ticks else None,
        "final_poses": [[finite_or_none(c) for c in p] for p in trace.poses[-1]],
        "per_robot": per_robot,
        "missed_controls": missed,
        "topology_changes": [{"tick": e["k"], "t": e["k"] * sc.dt, "segment": e["segment"], "edges": e["edges_up"], "pinned": e["pins_up"]} for e in changes],
        "dropped_links": dropped,
        "unreachable": unreachable,
        "connectivity": connectivity_report(sc.topology, sc.n, sc.duration),
        "clipped_s": [float(x) for x in clipped] if trace.ticks else [None] * sc.n,
        "min_robot_distance": min_pairwise_distance(trace.poses),
        "min_obstacle_clearance": min_obstacle_clearance(trace.poses, sc.obstacles),
        "faults": faults,
        "rejected_messages": rejected,
        "trajectory_sha256": trajectory_sha256(trace.poses),
        "warnings": run_warnings(sc, trace),
    }
    if sc.topology.delay is not None:
        summary["delay"] = delay_statistics(sc, trace)
    return summary


def delay_statistics(sc: Scenario, trace: Trace) -> dict[str, Any]:
    """The delay model and, per directed link i <- j that the scenario uses (every robot link of
    the edge list, the leader link of every robot ever pinned), the delay in ticks over the run:
    mean, median, p95, min, max, and the mean in seconds."""
    model = sc.topology.delay
    if model is None:
        raise ValueError(f"scenario {sc.name!r} has no delay model")
    out: dict[str, Any] = {"model": model.describe(), "max_ticks": model.max_ticks, "links": {}}
    d = trace.delay
    if d is None or not d.shape[0]:
        return out
    for p, (to, frm) in enumerate(delay_links(sc.edge_list, sc.n)):
        if frm == 0 and not sc.ever_pinned(to):
            continue
        col = d[:, p].astype(np.float64)
        out["links"][link_name(to, frm)] = {
            "mean_ticks": float(col.mean()), "median_ticks": float(np.median(col)), "p95_ticks": float(np.percentile(col, 95)),
            "min_ticks": int(col.min()), "max_ticks": int(col.max()), "mean_s": float(col.mean()) * sc.dt,
        }
    return out


def strip_wall(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k not in WALL_FIELDS}
