"""The one way to read a run back: MCAP log -> validated wire messages -> TraceBuilder -> Trace.

``chatterfree summarize``, ``replay``, ``plot`` and ``resume`` all load a log here. Messages
read back are validated exactly like live ones (the wire decoders, with the run's robot and
edge counts), and the trace's size comes from what the file holds, not from what its
scenario declares, so a small file can never make the reader allocate a large trace.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chatterfree.consensus.scenario import Scenario, ScenarioError, origin_search, parse_scenario
from chatterfree.consensus.summary import RUNS_KEPT, build_summary
from chatterfree.consensus.trace import Trace
from chatterfree.runtime.exits import UsageError
from chatterfree.runtime.rejections import Rejections
from chatterfree.transport import keys, wire

from .mcapfile import META_CHATTERFREE, RunLog, read_run_log
from .tracebuild import TraceBuilder

__all__ = ["LoadedRun", "load_run", "load_ticks", "no_tick_reason", "prefill", "segments", "summarize", "run_outcome", "run_summary",
           "degraded"]

_TAKEN = {"clock", "applied", "event", "done", "report"}


@dataclass
class LoadedRun:
    scenario: Scenario
    trace: Trace
    builder: TraceBuilder
    log: RunLog  # the last segment's
    rejected: Rejections
    segments: list[Path] = field(default_factory=list)
    first_tick: int = 0  # the tick the last segment started at (a resumed run's)
    world_messages: int = 0  # messages of the world (and reports) in the files, valid or not
    cut: str | None = None  # why reading a segment stopped early (a file cut short), else None


def segments(path: str | Path) -> list[Path]:
    """A run log and the segments that continue it after a resume: run.mcap, run-2.mcap, ..."""
    p = Path(path)
    out = [p]
    if not p.is_file():
        return out  # nothing continues what is not a log (the reader then says what is wrong)
    n = 2
    while (nxt := p.with_name(f"{p.stem}-{n}{p.suffix}")).is_file():
        out.append(nxt)
        n += 1
    return out


def _read(p: Path) -> RunLog:
    if not p.is_file():
        raise UsageError(f"{p}: no such file")
    try:
        return read_run_log(p)
    except Exception as exc:  # not MCAP at all
        raise UsageError(f"{p}: not a readable MCAP log ({type(exc).__name__})") from None


def messages(rl: RunLog, ctx: wire.Ctx, rejected: Rejections) -> Iterator[wire.Message]:
    """The validated wire messages of one log, in file order; the invalid ones counted by reason."""
    for topic, _log_ns, payload in rl.wire:
        spec = keys.spec_of(topic)
        if spec is None or spec.kind not in _TAKEN:
            continue
        try:
            msg = wire.decode(payload, wire.SCHEMAS[spec.kind][0], ctx)
        except wire.WireError as exc:
            rejected.count(exc.reason)
            continue
        if isinstance(msg, wire.Report) and topic != f"report/{msg.role}/{msg.id}":
            rejected.count("id_key_mismatch")
            continue
        yield msg


def first_tick_of(rl: RunLog) -> int:
    raw = rl.metadata.get(META_CHATTERFREE, {}).get("first_tick", "0")
    return int(raw) if raw.isdigit() else 0


def load_run(path: str | Path) -> LoadedRun:
    """Load a run log, with the segments that continue it; a log cut short by a crash gives
    its complete prefix. A segment that was continued counts only up to where its
    continuation starts (what it holds beyond, the resumed run did again)."""
    paths = segments(path)
    logs = [_read(p) for p in paths]
    toml = logs[0].scenario_toml
    if not toml:
        raise UsageError(f"{path}: the log holds no scenario attachment")
    try:
        origin = logs[0].scenario_meta.get("origin") or str(path)
        sc = parse_scenario(toml, origin, search=origin_search(origin))
    except ScenarioError as exc:
        raise UsageError(f"{path}: its scenario does not load: {exc}") from None
    for p, rl in zip(paths[1:], logs[1:]):
        if rl.scenario_toml != toml:
            raise UsageError(f"{p}: continues {paths[0].name} but holds another scenario")
    starts = [first_tick_of(rl) for rl in logs]
    clocks = sum(1 for rl in logs for topic, _t, _p in rl.wire if topic == "clock")
    builder = TraceBuilder(sc, capacity=clocks + 1)
    rejected = Rejections()
    feed(builder, logs, [*starts[1:], None], rejected)
    world = sum(1 for rl in logs for topic, _t, _p in rl.wire if (spec := keys.spec_of(topic)) is not None and spec.kind in _TAKEN)
    cut = next((f"{p.name}: {rl.error}" if len(logs) > 1 else rl.error for p, rl in zip(paths, logs) if rl.recovered and rl.error), None)
    return LoadedRun(sc, builder.finish(), builder, logs[-1], rejected, paths, starts[-1], world, cut)


def no_tick_reason(run: LoadedRun) -> str | None:
    """Why a loaded log gives no tick (None if it gives one): the file is cut before any
    message of the world, it holds none, every one is malformed, or tick 0 is incomplete."""
    if run.trace.ticks > 0:
        return None
    read, cut = run.world_messages, run.cut
    if read == 0:
        if cut is not None:
            return f"the file is cut short before any message of the world: {cut}"
        return "the log holds its scenario but no message of the world"
    b = run.builder
    valid_clocks, valid_applied = int(b.clock_seen.sum()), int(b.applied_seen.sum())
    if valid_clocks == 0 and valid_applied == 0 and run.rejected:
        why = ", ".join(f"{reason} {count}" for reason, count in sorted(run.rejected.items()))
        return f"no valid clock or applied message among the {read} messages of the world; refused: {why}"
    return (f"tick 0 is incomplete ({valid_clocks} clock and {valid_applied} applied messages valid; a tick needs its "
            "clock, its applied and the next clock)" + (f"; the file is cut short: {cut}" if cut else ""))


def load_ticks(path: str | Path) -> LoadedRun:
    """:func:`load_run` for a command that needs at least one tick: UsageError
    ``PATH: no tick could be read (why)`` for a log that gives none."""
    run = load_run(path)
    why = no_tick_reason(run)
    if why is not None:
        raise UsageError(f"{path}: no tick could be read ({why})")
    return run


def feed(builder: TraceBuilder, logs: list[RunLog], untils: list[int | None], rejected: Rejections) -> None:
    """Give ``builder`` the messages of each log; a log with an ``until`` tick only its ticks
    before it (from there on its continuation holds the run: a resumed run did them again),
    and the outages injected at that tick (the resumed run applies them without announcing)."""
    sc = builder.sc
    ctx = wire.Ctx(robots=sc.n, edges=len(sc.edge_list))
    for rl, until in zip(logs, untils):
        for msg in messages(rl, ctx, rejected):
            if until is not None:
                k = getattr(msg, "k", None)
                kept_inject = isinstance(msg, wire.Event) and msg.type == "inject" and k == until
                if k is None or (k >= until and not kept_inject) or isinstance(msg, wire.Done):
                    continue
            why = builder.add(msg)
            if why is not None:
                rejected.count(why)


def prefill(builder: TraceBuilder, path: str | Path, until: int) -> list[Path]:
    """Give a resumed run's recorder what the earlier segments of its log hold before tick
    ``until``; returns those segments."""
    paths = segments(path)
    logs = [_read(p) for p in paths]
    starts = [first_tick_of(rl) for rl in logs]
    feed(builder, logs, [*[min(s, until) for s in starts[1:]], until], Rejections())
    return paths


def run_outcome(sc: Scenario, trace: Trace, builder: TraceBuilder, first_tick: int = 0) -> dict[str, object]:
    """completed, end_reason and log_matches_world of a run, from the world's own done.

    A run is complete only if the world said so *and* the trace reaches the last tick. The
    world's hash covers the ticks it ran: from ``first_tick`` on for a resumed run.
    """
    done = builder.done
    reason = done.reason if done is not None else "no_done_message"
    completed = bool(done is not None and reason == "completed" and trace.ticks == sc.ticks)
    from chatterfree.consensus.trace import trajectory_sha256

    matches = bool(done is not None and done.k == trace.ticks and done.sha256 == trajectory_sha256(trace.poses[first_tick:]))
    missing = builder.progress().missing
    return {"completed": completed, "end_reason": reason, "log_matches_world": matches,
            "stopped_at_tick": trace.ticks, "ticks_planned": sc.ticks, "missing_ticks": spans(missing)[:RUNS_KEPT],
            "missing_tick_count": len(missing)}


def spans(ticks: list[int]) -> list[dict[str, int]]:
    """Ascending ticks as runs of consecutive ones: [{from_tick, to_tick, count}], to_tick exclusive."""
    out: list[dict[str, int]] = []
    for k in ticks:
        if out and out[-1]["to_tick"] == k:
            out[-1]["to_tick"] = k + 1
            out[-1]["count"] += 1
        else:
            out.append({"from_tick": k, "to_tick": k + 1, "count": 1})
    return out


def run_summary(sc: Scenario, trace: Trace, builder: TraceBuilder, *, no_done: str = "no_done_message",
                first_tick: int = 0) -> dict[str, object]:
    """summary.json of a co-simulation: the core summary, the world's outcome, and what the
    processes reported (outages, intrusions, the world's wall time). ``no_done`` is the end
    reason to give when the world's done never came."""
    s = build_summary(sc, trace, engine="cosim")
    outcome = run_outcome(sc, trace, builder, first_tick)
    if first_tick:
        outcome["resumed_at_tick"] = first_tick
    if builder.done is None:
        outcome["end_reason"] = no_done
    s.update(outcome)
    world = builder.reports.get("world/0")
    if world is not None:
        for key in ("wall_s", "ticks_per_s", "outages", "intrusions", "realtime", "pace", "plant"):
            if key in world.extra:
                s[key] = world.extra[key]
    intrusions = list(s.get("intrusions") or [])
    for key in sorted(builder.reports):
        rep = builder.reports[key]
        if rep.role in ("follower", "leader"):
            intrusions += list(rep.extra.get("intrusions") or [])
    s["intrusions"] = intrusions
    s.setdefault("outages", [])
    for ev in trace.events:
        if ev.get("type") == "startup_timeout":
            s["startup_missing"] = ev.get("missing", [])
    return s


def degraded(summary: dict[str, Any]) -> bool:
    """Finished, but with faults: dead, late or rejoined robots, missed controls, intrusions.

    In the real-time mode a control that missed its tick is held or applied late, by design:
    those are counted in ``realtime`` and do not make the run degraded (a dead robot does)."""
    missed = summary.get("missed_controls")
    missed_count = isinstance(missed, dict) and missed.get("count") and not summary.get("realtime")
    return bool(summary.get("faults") or missed_count or summary.get("intrusions") or summary.get("outages"))


def summarize(path: str | Path) -> dict[str, object]:
    """summary.json recomputed from the log alone (the live recorder computes the same);
    UsageError for a log that gives no tick (:func:`load_ticks`)."""
    run = load_ticks(path)
    return run_summary(run.scenario, run.trace, run.builder, first_tick=run.first_tick)
