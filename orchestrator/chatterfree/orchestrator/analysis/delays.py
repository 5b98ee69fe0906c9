"""``chatterfree delays``: how much communication delay a scenario's formation survives.

Each case is one in-process run of the scenario with its ``[topology.delay]`` replaced by a
delay of d ticks on every robot-robot link (``--model fixed``), or drawn uniformly from
0..d per link and tick (``--model uniform``); ``--leader`` delays the leader's reference by
the same d (by default it stays fresh). The cases run in parallel, one per worker process.

Output: a markdown table on stdout (or JSON with ``--json``) with the final formation error,
the settling time, the error's mean and ripple over the steady-state window and the
steady-state TV/s of v, and ``delay.png``: final error and settling time against the delay,
with the settling tolerance and the first delay at which the formation no longer converges
(final error below the tolerance and a settling time) marked.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from chatterfree.runtime.exits import UsageError

from .studyio import jobs, json_safe, positive

FIGURE = "delay.png"
MODELS = ("fixed", "uniform")
ENGINES = ("vectorized", "inproc")
MAX_CASES = 200
DIVERGED_M = 1e3  # formation error (m) above which a case counts as diverged


def add_delays_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("delays", help="formation error and settling against communication delay (table and delay.png)")
    _add_arguments(p)
    return p


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default="paper", help="built-in name or TOML file (default: paper)")
    p.add_argument("--ticks", default="0,1,2,3,5,10,20,50", help="comma-separated delays in ticks (default: 0,1,2,3,5,10,20,50)")
    p.add_argument("--model", default="fixed", choices=MODELS,
                   help="fixed: d ticks on every robot link; uniform: 0..d ticks per link and tick (default fixed)")
    p.add_argument("--leader", action="store_true", help="delay the leader's reference by d ticks too (default: fresh)")
    p.add_argument("--dt", default=None, help="sampling period in s (default: the scenario's); a smaller dt resolves smaller delays")
    p.add_argument("--duration", default=None, help="override the scenario's duration (s)")
    p.add_argument("--engine", default="vectorized", choices=ENGINES, help="in-process engine (default vectorized)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a markdown table")
    p.add_argument("--out", default=".", help=f"directory for {FIGURE} (default: current directory)")
    p.add_argument("--jobs", default=None, help="worker processes (default: os.cpu_count())")


def parse_ticks(text: str) -> list[int]:
    items = [s.strip() for s in str(text).split(",")]
    out: list[int] = []
    for s in items:
        try:
            d = int(s)
        except ValueError:
            raise UsageError(f"--ticks: expected comma-separated integer numbers of ticks, got {s!r}") from None
        if d < 0:
            raise UsageError(f"--ticks: a delay is at least 0 ticks, got {d}")
        if d not in out:
            out.append(d)
    if not out or len(out) > MAX_CASES:
        raise UsageError(f"--ticks: between 1 and {MAX_CASES} delays, got {len(out)}")
    return sorted(out)


def case_text(source: str, origin: str, ticks: int, model: str, leader: bool, dt: float | None, duration: float | None) -> str:
    """The scenario's TOML with its delay table replaced by this case's (checked by the loader)."""
    from chatterfree.consensus.scenario import ScenarioError, parse_scenario
    from chatterfree.consensus.scenariobuild import scenario_text

    try:
        data = tomllib.loads(source)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{origin}: not valid TOML: {exc}") from None
    top = data.setdefault("topology", {})
    top["delay"] = {"model": "fixed", "ticks": ticks} if model == "fixed" else {"model": "uniform", "min": 0, "max": ticks}
    top["delay"]["leader"] = ticks if leader else 0
    if dt is not None:
        data["dt"] = dt
    if duration is not None:
        data["duration"] = duration
    text = scenario_text(data)
    parse_scenario(text, f"{origin} (delay {ticks} ticks)")  # every case is valid before any runs
    return text


def run_case(spec: dict[str, Any]) -> dict[str, Any]:
    """One delay: spec = {text, origin, ticks, engine}. A diverging run is a row, not an error."""
    from chatterfree.consensus.engine import run_inproc
    from chatterfree.consensus.metrics import formation_errors, steady_window
    from chatterfree.consensus.scenario import parse_scenario
    from chatterfree.consensus.summary import build_summary
    from chatterfree.consensus.vectorized import VectorizedUnsupported, run_vectorized

    sc = parse_scenario(spec["text"], spec["origin"])
    row: dict[str, Any] = {"delay_ticks": spec["ticks"], "delay_ms": spec["ticks"] * sc.dt * 1e3, "dt": sc.dt}
    t0 = time.perf_counter()
    engine = spec["engine"]
    with np.errstate(all="ignore"):
        try:
            try:
                trace = run_vectorized(sc) if engine == "vectorized" else run_inproc(sc)
            except VectorizedUnsupported:
                engine = "inproc"
                trace = run_inproc(sc)
            s = build_summary(sc, trace, engine=engine)
        except (OverflowError, FloatingPointError, ZeroDivisionError, ValueError) as exc:
            row.update(engine=engine, error=f"{type(exc).__name__}: {exc}", final_error=None, settling_time=None, steady_mean=None,
                       steady_ripple=None, tv_per_s_v=None, diverged=True, converged=False, wall_s=time.perf_counter() - t0)
            return row
    err = formation_errors(trace.poses, trace.leader, sc.offsets).max(axis=1)
    win = steady_window(trace.ticks, sc.analysis.steady_fraction)
    steady = err[win.start:win.stop + 1]
    fe = s["final_formation_error"]
    diverged = fe is None or not math.isfinite(fe) or fe > DIVERGED_M
    row.update(engine=engine, final_error=fe, settling_time=s["settling_time"],
               steady_mean=float(steady.mean()) if steady.size else None,
               steady_ripple=float(steady.max() - steady.min()) if steady.size else None,
               tv_per_s_v=s["tv_per_s"]["v"], diverged=bool(diverged),
               converged=bool(not diverged and fe < sc.analysis.settle_tol and s["settling_time"] is not None),
               wall_s=time.perf_counter() - t0)
    return row


def study(scenario: str, ticks: list[int], *, model: str = "fixed", leader: bool = False, dt: float | None = None,
          duration: float | None = None, engine: str = "vectorized", jobs: int = 1) -> dict[str, Any]:
    """Every delay of ``ticks`` on ``scenario``; the result as plain data."""
    from chatterfree.consensus.scenario import load_scenario

    sc = load_scenario(scenario)
    specs = [{"text": case_text(sc.source, sc.origin, d, model, leader, dt, duration), "origin": sc.origin, "ticks": d,
              "engine": engine} for d in ticks]
    if jobs == 1 or len(specs) == 1:
        rows = [run_case(s) for s in specs]
    else:
        with ProcessPoolExecutor(max_workers=min(jobs, len(specs))) as pool:
            rows = list(pool.map(run_case, specs))
    limit = next((r for r in rows if not r["converged"]), None)
    last_ok = [r for r in rows if r["converged"] and (limit is None or r["delay_ticks"] < limit["delay_ticks"])]
    case_dt = rows[0]["dt"]
    return {
        "scenario": sc.name, "source": scenario, "model": model, "leader_delayed": leader, "dt": case_dt,
        "duration": duration if duration is not None else sc.duration, "settle_tol": sc.analysis.settle_tol,
        "steady_fraction": sc.analysis.steady_fraction, "cases": rows,
        "largest_converging": None if not last_ok else {"ticks": last_ok[-1]["delay_ticks"], "ms": last_ok[-1]["delay_ms"]},
        "first_not_converging": None if limit is None else {"ticks": limit["delay_ticks"], "ms": limit["delay_ms"]},
    }


def _g(x: Any, fmt: str = ".3g") -> str:
    return "—" if x is None else format(x, fmt)


def format_markdown(result: dict[str, Any]) -> str:
    what = "every robot link" + (" and the leader's reference" if result["leader_delayed"] else " (leader's reference fresh)")
    dist = "fixed d" if result["model"] == "fixed" else "uniform in 0..d"
    lines = [f"### {result['scenario']}: delay {dist} ticks on {what}, dt = {result['dt']:g} s, {result['duration']:g} s", "",
             "| delay (ticks) | delay (ms) | final error (m) | settling (s) | steady mean error (m) | steady ripple (m) "
             "| TV/s v (m/s²) | converged |", "|---|---|---|---|---|---|---|---|"]
    for r in result["cases"]:
        ts = r["settling_time"]
        settle = "—" if r["diverged"] else ("never" if ts is None else f"{ts:.2f}")
        conv = "**diverged**" if r["diverged"] else ("yes" if r["converged"] else "no")
        lines.append(f"| {r['delay_ticks']} | {r['delay_ms']:g} | {_g(r['final_error'])} | {settle} | {_g(r['steady_mean'])} "
                     f"| {_g(r['steady_ripple'])} | {_g(r['tv_per_s_v'])} | {conv} |")
    lines.append("")
    ok, bad = result["largest_converging"], result["first_not_converging"]
    tol = result["settle_tol"]
    if bad is None:
        lines.append(f"Every delay tried converges (final error < {tol:g} m and a settling time).")
    else:
        lines.append(f"The formation no longer converges (final error < {tol:g} m) from {bad['ticks']} ticks "
                     f"({bad['ms']:g} ms) on" + (f"; the largest delay tried that converges is {ok['ticks']} ticks ({ok['ms']:g} ms)."
                                                 if ok else "; no delay tried converges."))
    for r in result["cases"]:
        if r.get("error"):
            lines.append(f"- note: delay {r['delay_ticks']} stopped: {r['error']}")
    return "\n".join(lines) + "\n"


def plot_delays(result: dict[str, Any], path: Path) -> Path:
    """Final error (log scale, with the tolerance) and settling time against the delay in ms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["cases"]
    ms = np.array([r["delay_ms"] for r in rows])
    fe = np.array([np.nan if r["final_error"] is None else r["final_error"] for r in rows])
    ripple = np.array([np.nan if r["steady_ripple"] is None else r["steady_ripple"] for r in rows])
    tol = result["settle_tol"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    pos = np.where(fe > 0, fe, np.nan)
    ax1.plot(ms, pos, "o-", color="tab:blue", label="final formation error")
    ax1.plot(ms, np.where(ripple > 0, ripple, np.nan), "s--", color="tab:purple", ms=4, lw=0.8, label="steady-state ripple")
    ax1.axhline(tol, color="tab:green", lw=1, ls=":", label=f"settling tolerance {tol:g} m")
    ax1.set_yscale("log")
    ax1.set_xlabel("delay (ms)")
    ax1.set_ylabel("m")
    ax1.set_title("formation error against delay")
    ax1.grid(True, which="both", lw=0.3)
    settle = [r["settling_time"] for r in rows]
    got = [(m, t) for m, t in zip(ms, settle) if t is not None]
    never = [m for m, t, r in zip(ms, settle, rows) if t is None and not r["diverged"]]
    if got:
        ax2.plot([m for m, _ in got], [t for _, t in got], "o-", color="tab:orange", label="settling time")
    top = result["duration"]
    if never:
        ax2.plot(never, [top] * len(never), "x", color="tab:red", ms=8, label="never settles")
    ax2.set_ylim(0, top * 1.05)
    ax2.set_xlabel("delay (ms)")
    ax2.set_ylabel("s")
    ax2.set_title(f"settling time (to {tol:g} m)")
    ax2.grid(True, lw=0.3)
    bad = result["first_not_converging"]
    positive = ms[ms > 0]
    for ax in (ax1, ax2):
        if positive.size:  # linear up to the smallest delay tried, logarithmic beyond
            ax.set_xscale("symlog", linthresh=float(positive.min()), linscale=0.5)
            ax.set_xlim(-0.2 * float(positive.min()), 1.3 * float(ms.max()))
        if bad is not None:
            ax.axvline(bad["ms"], color="tab:red", lw=1, alpha=0.6, label=f"no convergence from {bad['ms']:g} ms")
        ax.legend(fontsize=8, loc="best")
    dist = "fixed" if result["model"] == "fixed" else "uniform 0..d"
    lead = ", leader delayed too" if result["leader_delayed"] else ""
    fig.suptitle(f"{result['scenario']}: delay on every robot link ({dist}{lead}), dt = {result['dt']:g} s")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def cmd_delays(args: argparse.Namespace) -> int:
    from chatterfree.runtime.files import prepare_out_dir

    ticks = parse_ticks(args.ticks)
    dt = None if args.dt is None else positive(args.dt, "--dt")
    duration = None if args.duration is None else positive(args.duration, "--duration")
    workers = jobs(args.jobs)
    out = prepare_out_dir(args.out)
    t0 = time.perf_counter()
    result = study(args.scenario, ticks, model=args.model, leader=args.leader, dt=dt, duration=duration, engine=args.engine,
                   jobs=workers)
    result["wall_s"] = time.perf_counter() - t0
    fig = plot_delays(result, out / FIGURE)
    result["figure"] = str(fig)
    if args.json:
        print(json.dumps(json_safe(result), indent=2, allow_nan=False))
    else:
        sys.stdout.write(format_markdown(result))
    sys.stdout.flush()
    sys.stderr.write(f"wrote {fig} ({len(result['cases'])} delays in {result['wall_s']:.1f} s on {jobs} workers)\n")
    return 0
