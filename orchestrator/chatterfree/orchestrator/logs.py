"""Commands that work from a run's MCAP log alone: summarize, replay, plot."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from chatterfree.consensus.summary import build_summary
from chatterfree.recorder.runlog import load_ticks, summarize
from chatterfree.runtime.files import write_json


def cmd_summarize(args: argparse.Namespace) -> int:
    s = summarize(args.log)
    if args.out:
        write_json(Path(args.out), s)
    else:
        json.dump(s, sys.stdout, indent=2)
        sys.stdout.write("\n")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from chatterfree.drawing.rerun import replay_trace, spawnable_viewer
    from chatterfree.drawing.style import SceneGeometry

    from .view.cliargs import replay_options

    if not args.save:
        spawnable_viewer()  # no viewer binary or no display: say so before loading the log
    run = load_ticks(args.log)
    sc, trace = run.scenario, run.trace
    if run.log.recovered:
        print(f"{args.log}: truncated log ({run.log.error}); recovered {trace.ticks} complete ticks")
    replay_trace(trace, SceneGeometry.from_scenario(sc), replay_options(args), save=args.save)
    if args.save:
        print(f"wrote {args.save} ({trace.ticks} ticks)")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from chatterfree.drawing.figures import write_run_figures

    run = load_ticks(args.log)
    out = Path(args.out) if args.out else Path(args.log).resolve().parent
    out.mkdir(parents=True, exist_ok=True)
    s = build_summary(run.scenario, run.trace, engine="cosim")
    paths = write_run_figures(run.scenario, run.trace, s, out)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0
