"""``chatterfree run --engine inproc``: the whole run in one loop, with a progress bar."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.summary import build_summary

from .outputs import write_json, write_run_figures
from .progress import TickProgress


def run_inproc_cli(sc, out: Path, args) -> int:
    t0 = time.perf_counter()
    with TickProgress(sc.ticks, enabled=not args.quiet) as bar:
        trace = run_inproc(sc, progress=bar.update)
    wall = time.perf_counter() - t0
    summary = build_summary(sc, trace, engine="inproc")
    summary["wall_s"] = wall
    summary["ticks_per_s"] = trace.ticks / wall if wall > 0 else None
    write_json(out / "summary.json", summary)
    (out / "scenario.toml").write_text(sc.source)
    if not args.no_figures:
        write_run_figures(sc, trace, summary, out)
    _report(out, summary)
    return 0


def _report(out: Path, s: dict) -> None:
    ts = s["settling_time"]
    print(
        f"{s['scenario']} ({s['engine']}): final formation error {s['final_formation_error']:.3g} m, "
        f"settling time {'never' if ts is None else f'{ts:.2f} s'}, TV/s v {s['tv_per_s']['v']:.3g}, "
        f"{s['ticks_per_s']:.0f} ticks/s"
    )
    print(f"wrote {out}/summary.json" + ("" if not (out / "formation.png").exists() else f", {out}/formation.png, inputs.png, error.png, safety.png"))
    sys.stdout.flush()
