"""Commands that work from a run's MCAP log alone: summarize, replay, plot."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from chatterfree.consensus.scenario import ScenarioError, parse_scenario
from chatterfree.consensus.summary import build_summary

from .errors import UsageError
from .outputs import write_json, write_run_figures
from .tracebuild import TraceBuilder

_ORDER = ("clock", "state", "leader", "feedforward", "applied", "event", "done", "report")


def load_log(path: str):
    """(scenario, trace, builder, run_log) rebuilt from an MCAP file (truncated files too)."""
    from .mcap_log import read_run_log

    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{path}: no such file")
    try:
        rl = read_run_log(p)
    except Exception as exc:  # a file that is not MCAP at all
        raise UsageError(f"{path}: not a readable MCAP log ({type(exc).__name__}: {exc})") from None
    if not rl.scenario_toml:
        raise UsageError(f"{path}: the log holds no scenario attachment")
    try:
        sc = parse_scenario(rl.scenario_toml, rl.scenario_meta.get("origin") or str(p))
    except ScenarioError as exc:
        raise UsageError(f"{path}: its scenario does not load: {exc}") from None
    b = TraceBuilder(sc)
    topics = sorted(rl.wire, key=lambda t: (_ORDER.index(t.split("/")[0]) if t.split("/")[0] in _ORDER else 99, t))
    for topic in topics:
        for _log_ns, msg in rl.wire[topic]:
            if isinstance(msg, dict) and "kind" in msg:
                b.add(topic, msg, trusted=True)
    return sc, b.finish(), b, rl


def summary_from_log(path: str) -> dict:
    """Recompute summary.json from the log alone (the live recorder does the same)."""
    sc, trace, b, _rl = load_log(path)
    s = build_summary(sc, trace, engine="cosim")
    done = b.done
    s["completed"] = bool(done and done["reason"] == "completed")
    s["end_reason"] = done["reason"] if done else "no_done_message"
    s["log_matches_world"] = bool(done and done["sha256"] == s["trajectory_sha256"] and done["k"] == trace.ticks)
    return s


def cmd_summarize(args) -> int:
    s = summary_from_log(args.log)
    if args.out:
        write_json(Path(args.out), s)
    else:
        json.dump(s, sys.stdout, indent=2)
        sys.stdout.write("\n")
    return 0


def cmd_replay(args) -> int:
    from .replay import replay_trace

    sc, trace, _b, rl = load_log(args.log)
    if rl.recovered:
        print(f"{args.log}: truncated log ({rl.error}); recovered {trace.ticks} complete ticks from {rl.messages_read} messages")
    replay_trace(trace, sc.offsets, sc.edge_list, obstacles=[(o.center[0], o.center[1], o.radius) for o in sc.obstacles], save=args.save)
    if args.save:
        print(f"wrote {args.save} ({trace.ticks} ticks)")
    return 0


def cmd_plot(args) -> int:
    sc, trace, _b, _rl = load_log(args.log)
    out = Path(args.out) if args.out else Path(args.log).resolve().parent
    out.mkdir(parents=True, exist_ok=True)
    s = build_summary(sc, trace, engine="cosim")
    paths = write_run_figures(sc, trace, s, out)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0
