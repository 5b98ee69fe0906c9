"""The invariants of a chaos run, checked on plain data: the schedule, what was done, the run's
summary, the log's events and summary, the replay's result and what was left behind.

Each check returns an :class:`Invariant` (held or not, and what it found). A recorded fault
must fall in its action's tick window (:class:`~.execute.Executed`), and everything the run
recorded must be caused by an action: a fault, an outage, an inject event or an intrusion
that no action explains is a finding.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from chatterfree.consensus.summary import strip_wall

from ..launch.local import ORCHESTRATOR_KEYS
from .execute import Executed
from .schedule import Action, expectation

__all__ = ["Invariant", "Evidence", "check_all", "INVARIANTS"]

INVARIANTS = ("ends", "log_whole", "faults_recorded", "exact_replay", "converges")
LIVE_ONLY = ORCHESTRATOR_KEYS  # keys the orchestrator may add to the live summary only


@dataclass(frozen=True)
class Invariant:
    name: str
    held: bool
    detail: str


@dataclass(frozen=True)
class Evidence:
    """What a chaos run left, as plain data."""

    exit_code: int
    summary: dict[str, Any] | None  # the live summary.json
    log_summary: dict[str, Any] | None  # ``summarize`` of its log (None: no log)
    events: list[dict[str, Any]]  # the log's events
    replay_code: int | None  # ``reproduce``'s exit code (None: not run)
    replay_detail: str
    leftovers: list[str]  # processes, ports or namespaces left behind
    deadline: float


def _ends(ev: Evidence) -> Invariant:
    ok_code = ev.exit_code in (0, 3)
    why = [] if ok_code else [f"exit code {ev.exit_code}"]
    why += [f"left behind: {x}" for x in ev.leftovers]
    return Invariant("ends", ok_code and not ev.leftovers, "; ".join(why) or f"exit {ev.exit_code}; nothing left behind")


def _log_whole(ev: Evidence) -> Invariant:
    s, ls = ev.summary, ev.log_summary
    if s is None or ls is None:
        return Invariant("log_whole", False, "no live summary" if s is None else "no log summary")
    why = []
    if not s.get("completed"):
        why.append(f"not completed ({s.get('end_reason')})")
    if s.get("missing_ticks"):
        why.append(f"missing ticks {s.get('missing_ticks')}")
    if s.get("stopped_at_tick") != s.get("ticks_planned"):
        why.append(f"stopped at tick {s.get('stopped_at_tick')} of {s.get('ticks_planned')}")
    if not s.get("log_matches_world"):
        why.append("the log's trace does not hash to the world's")
    live = {k: v for k, v in strip_wall(s).items() if k not in LIVE_ONLY}
    again = strip_wall(ls)
    differ = sorted(k for k in set(live) | set(again) if live.get(k) != again.get(k))
    if differ:
        why.append(f"summarize differs from the live summary in {differ}")
    return Invariant("log_whole", not why, "; ".join(why) or f"ticks 0..{s.get('ticks')} all present; summarize = live summary")


def _in(k: Any, e: Executed) -> bool:
    return isinstance(k, int) and e.tick_from <= k <= e.tick_to


def _faults_recorded(actions: Sequence[Action], done: Sequence[Executed], ev: Evidence) -> Invariant:
    s = ev.summary or {}
    faults = list(s.get("faults") or [])
    outages = list(s.get("outages") or [])
    intrusions = list(s.get("intrusions") or [])
    injects = [e for e in ev.events if e.get("type") == "inject"]
    intrusion_events = [e for e in ev.events if e.get("type") == "intrusion"]
    by_index = {a.index: a for a in actions}
    bursts: dict[str | None, int] = {}
    explained: dict[str, set[int]] = {"fault": set(), "outage": set(), "inject": set(), "intrusion": set()}
    why = [f"action {a.index} ({a.kind}) was never reached" for a in actions if a.index not in {e.index for e in done}]
    for e in done:
        a = by_index[e.index]
        if e.status != "applied":  # a schedule not applied whole is not a verified run
            why.append(f"action {a.index} ({a.kind}) was {e.status}: {e.detail.get('why')}")
            continue
        want = expectation(a, ev.deadline)
        if want == "fault":
            hit = [n for n, f in enumerate(faults) if f.get("robot") == a.robot and _in(f.get("tick"), e) and n not in explained["fault"]]
            if not hit:
                why.append(f"action {a.index} ({a.kind} {a.role} {a.robot}, ticks {e.tick_from}-{e.tick_to}): no fault recorded")
                continue
            explained["fault"].add(hit[0])
            tick = faults[hit[0]]["tick"]
            back = [n for n, o in enumerate(outages) if o.get("robot") == a.robot and o.get("from_tick") == tick]
            if back:
                explained["outage"].update(back)
            else:
                why.append(f"action {a.index}: robot {a.robot} marked dead at tick {tick} never rejoined")
        elif want == "inject":
            op = "drop" if a.kind == "drop" else "isolate"
            hit = [n for n, x in enumerate(injects) if x.get("op") == op and _in(x.get("k"), e)
                   and (list(a.edge) if a.edge else None) == x.get("edge") and a.robot == x.get("robot")]
            if hit:
                explained["inject"].add(hit[0])
            else:
                why.append(f"action {a.index} ({a.kind}, ticks {e.tick_from}-{e.tick_to}): no inject event")
        elif want == "intrusion":
            # the world announces the first sample of each (key, source) as an event; later bursts on that key are in its count
            bursts[a.key] = bursts.get(a.key, 0) + 1
            hit = [n for n, x in enumerate(intrusion_events) if x.get("key") == a.key and _in(x.get("k"), e)]
            earlier = any(x.get("key") == a.key and isinstance(x.get("k"), int) and x["k"] < e.tick_from for x in intrusion_events)
            counted = sum(int(i.get("count") or 0) for i in intrusions if i.get("key") == a.key)
            if (hit or earlier) and counted >= bursts[a.key]:
                explained["intrusion"].update(hit)
            else:
                why.append(f"action {a.index} (malformed on {a.key}, ticks {e.tick_from}-{e.tick_to}): no intrusion recorded")
        elif want == "refused":
            code = e.detail.get("exit_code")
            if code != 2:
                why.append(f"action {a.index}: the duplicate controller of robot {a.robot} exited {code}, not 2 (refused)")
    keys = {a.key for a in actions if a.kind == "malformed"}
    why += [f"a fault no action caused: {f}" for n, f in enumerate(faults) if n not in explained["fault"]]
    why += [f"an outage no action caused: {o}" for n, o in enumerate(outages) if n not in explained["outage"]]
    why += [f"an inject event no action caused: {x}" for n, x in enumerate(injects) if n not in explained["inject"]]
    why += [f"an intrusion no action caused: {i}" for i in intrusions if i.get("key") not in keys]
    why += [f"an unexpected {x.get('type')} event at tick {x.get('k')}" for x in ev.events if x.get("type") == "duplicate_controller"]
    out_ticks = _out_spans(faults, outages, int(s.get("ticks") or 0))
    for run in (s.get("missed_controls") or {}).get("runs", []) if isinstance(s.get("missed_controls"), dict) else []:
        spans = out_ticks.get(run.get("robot"), [])
        if not any(a <= run.get("from_tick", -1) and run.get("to_tick", -1) <= b for a, b in spans):
            why.append(f"missed controls outside any outage: {run}")
    counts = f"{len(faults)} faults, {len(outages)} outages, {len(injects)} injects, {len(intrusions)} intrusions"
    return Invariant("faults_recorded", not why, "; ".join(why) or f"every action recorded and nothing else ({counts})")


def _out_spans(faults: list[dict[str, Any]], outages: list[dict[str, Any]], ticks: int) -> dict[int, list[tuple[int, int]]]:
    """Per robot, the tick spans [from, to) it was out (a fault without a rejoin: to the end)."""
    spans: dict[int, list[tuple[int, int]]] = {}
    closed = {(o["robot"], o["from_tick"]) for o in outages}
    for o in outages:
        spans.setdefault(o["robot"], []).append((o["from_tick"], o["to_tick"]))
    for f in faults:
        if (f["robot"], f["tick"]) not in closed:
            spans.setdefault(f["robot"], []).append((f["tick"], ticks))
    return spans


def _replay(ev: Evidence) -> Invariant:
    return Invariant("exact_replay", ev.replay_code == 0, ev.replay_detail)


def _converges(ev: Evidence) -> Invariant:
    s = ev.summary or {}
    tol, final = s.get("settle_tol"), s.get("final_formation_error")
    ticks = s.get("ticks")
    open_ = [u for u in s.get("unreachable") or [] if u.get("to_tick") == ticks]
    if open_:
        return Invariant("converges", True, f"not required: robots {[u.get('robot') for u in open_]} cannot reach the leader at the end")
    if tol is None or final is None:
        return Invariant("converges", False, f"final error {final}, tolerance {tol}")
    return Invariant("converges", final < tol, f"final formation error {final:.3g} m against the tolerance {tol:g} m")


def check_all(actions: Sequence[Action], done: Sequence[Executed], ev: Evidence) -> list[Invariant]:
    """Every invariant, in :data:`INVARIANTS` order."""
    return [_ends(ev), _log_whole(ev), _faults_recorded(actions, done, ev), _replay(ev), _converges(ev)]
