"""``chatterfree reproduce RUN_DIR``: the run again in process, from what its log recorded.

A co-simulation is its scenario plus what the world decided while it ran: the link state of
every tick (``clock.edges_up`` and ``pins_up``: random losses, scripted and injected outages),
which robot was marked dead at which tick (the ``fault`` events) and when it was readmitted
(``rejoined``). :func:`fault_history` turns the log into a
:class:`~chatterfree.consensus.replay.FaultHistory`; the in-process engine replays it
(``run_inproc(history=...)``) and must give the run's own trajectory hash bit for bit. A log
it cannot replay exactly is refused with the reason (exit 2); a replay that differs is
reported with the first tick whose poses differ (exit 3).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.replay import FaultHistory, outages_from
from chatterfree.consensus.resume import ResumeRefused
from chatterfree.consensus.summary import build_summary
from chatterfree.consensus.trace import Trace, trajectory_sha256
from chatterfree.recorder.runlog import LoadedRun, load_run, no_tick_reason
from chatterfree.runtime import exits
from chatterfree.runtime.exits import UsageError
from chatterfree.runtime.files import write_json

__all__ = ["fault_history", "first_divergence", "reproduce", "add_reproduce_parser", "cmd_reproduce"]


def refusal(run: LoadedRun) -> str | None:
    """Why the log cannot be replayed exactly, or None."""
    sc = run.scenario
    if (why := no_tick_reason(run)) is not None:
        return f"no tick could be read ({why})"
    if run.builder.realtime:
        return "the run was on the wall clock (--realtime): which control arrived when is not a tick's decision"
    if sc.topology.delay is not None:
        return "the scenario has a delay model: which state each follower heard is not in the log"
    user = sc.law.user
    if user is not None and user.has_sampled:
        return f"the user law {user.entry} has a sampled() method, whose per-agent state the log does not hold"
    return None


def fault_history(run: LoadedRun) -> FaultHistory:
    """The links and robot outages the log recorded, over the scenario's ticks (ticks past the
    log's last are left with every link up: the replay stops before them)."""
    sc, trace = run.scenario, run.trace
    k = trace.ticks
    edge_up = np.ones((sc.ticks, len(sc.edge_list)), dtype=bool)
    pin_up = np.ones((sc.ticks, sc.n), dtype=bool)
    edge_up[:k], pin_up[:k] = trace.edge_up, trace.pin_up
    faults = [(int(e["robot"]), int(e["tick"])) for e in trace.events if e.get("type") == "fault"]
    rejoins = [(int(e["robot"]), int(e["from_tick"]), int(e["to_tick"])) for e in trace.events if e.get("type") == "rejoined"]
    seeds: dict[tuple[int, int], tuple[float, float]] = {}
    if sc.feedforward == "estimated":
        for robot, _f, to in rejoins:  # the replacement takes its estimate from the clock
            hats = run.builder.hats[to] if to < len(run.builder.hats) else None
            h = None if hats is None else hats[robot - 1]
            if h is not None:
                seeds[(robot, to)] = (float(h[0]), float(h[1]))
    return FaultHistory(edge_up, pin_up, outages_from(faults, rejoins), seeds)


def first_divergence(a: np.ndarray, b: np.ndarray) -> int | None:
    """The first tick whose poses differ in any bit (or whose counts differ), else None."""
    n = min(len(a), len(b))
    same = np.all(np.ascontiguousarray(a[:n], dtype="<f8").view(np.uint64) == np.ascontiguousarray(b[:n], dtype="<f8").view(np.uint64),
                  axis=(1, 2))
    bad = np.nonzero(~same)[0]
    if bad.size:
        return int(bad[0])
    return None if len(a) == len(b) else n


def _alive_mismatch(run: LoadedRun, history: FaultHistory) -> int | None:
    """The first tick whose clock marks other robots alive than the outages say (a fault the log does not name)."""
    b = run.builder
    for k in range(run.trace.ticks):
        if b.clock_seen[k] and tuple(bool(x) for x in b.alive[k]) != history.seen(k, run.scenario.n):
            return k
    return None


def replay(run: LoadedRun) -> tuple[Trace, FaultHistory]:
    """The replayed trace of the log's ticks; ResumeRefused for a log that cannot be replayed."""
    why = refusal(run)
    if why is not None:
        raise ResumeRefused(why)
    history = fault_history(run)
    last = run.trace.ticks
    done = [0]

    def progress(k: int) -> None:
        done[0] = k

    return run_inproc(run.scenario, progress, lambda: done[0] >= last, history=history), history


def reproduce(run_dir: Path, out: Path | None = None) -> tuple[int, dict[str, Any]]:
    """Replay ``run_dir``'s log; write ``out/summary.json`` (default ``run_dir/reproduced``).
    Exit OK if the trajectory hash equals the run's, DEGRADED if not; UsageError if it cannot."""
    log = run_dir / "run.mcap"
    if not log.is_file():
        raise UsageError(f"{run_dir}: no run.mcap (reproduce replays a co-simulation's log)")
    run = load_run(log)
    t0 = time.perf_counter()
    try:
        trace, history = replay(run)
    except ResumeRefused as exc:
        raise UsageError(f"cannot reproduce {run_dir}: {exc}") from None
    want, got = trajectory_sha256(run.trace.poses), trajectory_sha256(trace.poses)
    summary = build_summary(run.scenario, trace, engine="inproc")
    summary.update({
        "reproduces": str(run_dir), "run_trajectory_sha256": want, "matches": got == want,
        "first_divergent_tick": first_divergence(run.trace.poses, trace.poses), "alive_mismatch_tick": _alive_mismatch(run, history),
        "replayed_ticks": trace.ticks, "replayed_outages": [{"robot": o.robot, "from_tick": o.from_tick, "to_tick": o.to_tick}
                                                            for o in history.outages],
        "wall_s": time.perf_counter() - t0,
    })
    target = out if out is not None else run_dir / "reproduced"
    try:
        target.mkdir(parents=True, exist_ok=True)
        write_json(target / "summary.json", summary)
    except OSError as exc:
        raise exits.RunAborted(f"cannot write to {target}: {exc.strerror or exc}") from None
    return (exits.OK if got == want else exits.DEGRADED), summary


def add_reproduce_parser(sub: Any) -> None:
    p = sub.add_parser("reproduce", help="re-run a co-simulation in process from its log's faults; compare the trajectory hash")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run's output directory (holds run.mcap)")
    p.add_argument("--out", default=None, metavar="DIR", help="where summary.json of the replay goes (default RUN_DIR/reproduced)")


def cmd_reproduce(args: Any) -> int:
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise UsageError(f"{run_dir}: no such directory")
    code, s = reproduce(run_dir, Path(args.out) if args.out else None)
    verdict = "equals the run's" if s["matches"] else f"differs from the run's {s['run_trajectory_sha256']} from tick {s['first_divergent_tick']}"
    print(f"{s['scenario']} reproduced in process ({s['replayed_ticks']} ticks, {len(s['replayed_outages'])} outages): "
          f"trajectory_sha256 {s['trajectory_sha256']} {verdict} (exit code {code})")
    return code
