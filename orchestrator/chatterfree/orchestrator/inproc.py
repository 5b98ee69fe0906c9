"""``chatterfree run --engine inproc|vectorized``: the whole run in one loop, with a progress bar.

``inproc`` steps every agent's controller in turn (:func:`engine.run_inproc`); ``vectorized``
steps all agents at once with numpy (:func:`vectorized.run_vectorized`) and gives the same
trajectory. Both write the same files; the summary names the engine. SIGINT or SIGTERM ends
the run at the next tick: the summary of the ticks done is written, and the console says at
which tick it stopped (exit code 5).
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.scenario import Scenario
from chatterfree.consensus.summary import build_summary
from chatterfree.consensus.trace import Diverged, Trace
from chatterfree.consensus.vectorized import run_vectorized
from chatterfree.runtime import exits
from chatterfree.runtime.files import write_json

from .progress import TickProgress

ENGINES = ("inproc", "vectorized")


def run_engine(sc: Scenario, engine: str, *, progress: Callable[[int], None] | None = None,
               stop: Callable[[], bool] | None = None) -> tuple[Trace, dict[str, Any]]:
    """Run ``sc`` in one process; returns the trace and its summary, with the run's outcome
    (``completed``, ``end_reason``, ``stopped_at_tick``, ``ticks_planned``) and wall time."""
    if engine not in ENGINES:
        raise ValueError(f"engine {engine!r}: expected one of {', '.join(ENGINES)}")
    run = run_inproc if engine == "inproc" else run_vectorized  # looked up here: tests replace them
    t0 = time.perf_counter()
    trace = run(sc, progress=progress, stop=stop)
    wall = time.perf_counter() - t0
    summary = build_summary(sc, trace, engine=engine)
    completed = trace.ticks == sc.ticks
    summary.update(completed=completed, end_reason="completed" if completed else "interrupted", stopped_at_tick=trace.ticks,
                   ticks_planned=sc.ticks, wall_s=wall, ticks_per_s=trace.ticks / wall if wall > 0 else None)
    return trace, summary


def write_outputs(sc: Scenario, trace: Trace, summary: dict[str, Any], out: Path, *, figures: bool) -> list[Path]:
    """summary.json, scenario.toml and (``figures``) the PNG figures in ``out``; raises OSError."""
    write_json(out / "summary.json", summary)
    (out / "scenario.toml").write_text(sc.source)
    written = [out / "summary.json", out / "scenario.toml"]
    if figures:
        from chatterfree.drawing.figures import write_run_figures

        written += list(write_run_figures(sc, trace, summary, out))
    return written


def run_inproc_cli(sc: Scenario, out: Path, *, figures: bool = True, quiet: bool = False, engine: str = "inproc") -> int:
    stopped: list[int] = []

    def on_signal(signum: int, frame: object) -> None:
        stopped.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with TickProgress(sc.ticks, enabled=not quiet) as bar:
            trace, summary = run_engine(sc, engine, progress=bar.update, stop=lambda: bool(stopped))
    except Diverged as exc:
        print(f"chatterfree run: {exc}; nothing written (smaller gains, a smaller dt or the implicit-network "
              "discretisation keep the sampled law bounded: docs/chattering.md)", file=sys.stderr)
        return exits.ABORTED
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    try:
        write_outputs(sc, trace, summary, out, figures=figures and summary["completed"])
    except OSError as exc:
        print(f"chatterfree run: cannot write to {out}: {exc.strerror or exc}", file=sys.stderr)
        return exits.ABORTED
    ts = summary["settling_time"]
    tps = summary["ticks_per_s"]
    err = summary["final_formation_error"]
    print(f"{summary['scenario']} ({engine}): final formation error {'?' if err is None else f'{err:.3g}'} m, "
          f"settling time {'never' if ts is None else f'{ts:.2f} s'}, TV/s v {'?' if (tv := summary['tv_per_s']['v']) is None else f'{tv:.3g}'}, "
          f"{'?' if tps is None else f'{tps:.0f}'} ticks/s")
    for warning in summary["warnings"]:
        print(f"warning: {warning}")
    if not summary["completed"]:
        print(f"the run stopped at tick {summary['stopped_at_tick']} of {summary['ticks_planned']}: {summary['end_reason']}")
    print(f"wrote {out}/summary.json" + (f", {out}/formation.png, inputs.png, error.png, safety.png" if (out / "formation.png").exists() else ""))
    sys.stdout.flush()
    return exits.OK if summary["completed"] else exits.INTERRUPTED
