"""``chatterfree compare``: every law x discretisation x dt of one scenario, side by side.

Each case is one in-process run of the scenario with the law, the discretisation, dt (and
optionally the duration) replaced. The cases run in parallel, one per worker process; each
worker loads the scenario itself by name or path and returns a small dict of metrics plus,
when asked, the worst robot's v(t) over the steady-state window (the summary's window).

Output: a markdown table on stdout (or JSON with ``--json``), and ``chattering.png`` with
v(t) of the worst robot in the steady-state window, one panel per (law, discretisation) at
the smallest dt. The JSON has a ``goal`` section that checks the chatter-free goal for the
default discretisation (continuous law, ``implicit-network``): TV/s(v) <= 0.01 at every dt,
settling time and final error no worse than the naive explicit evaluation's at the same dt,
and convergence at the coarsest dt.

A case whose formation error becomes non-finite or exceeds ``DIVERGED_M`` is flagged
``diverged``; floating overflow inside a run is caught, so one diverging case never stops
the comparison.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path

import numpy as np

from chatterfree.runtime.exits import UsageError

from .studyio import jobs, json_safe, positive

DIVERGED_M = 1e3  # formation error (m) above which a case counts as diverged
GOAL_TV = 0.01  # the chatter-free goal: TV/s of v in the steady state at most this
GOAL_LAW = "continuous"
GOAL_DISC = "implicit-network"
BASELINE_DISC = "explicit"
FIGURE = "chattering.png"


# --------------------------------------------------------------------------------------
# argument parsing
def add_compare_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``compare`` on an argparse subparsers object and return its parser."""
    p = subparsers.add_parser("compare", help="compare laws x discretisations x dt on one scenario (chattering table and figure)")
    _add_arguments(p)
    return p


def _add_arguments(p: argparse.ArgumentParser) -> None:
    from chatterfree.consensus.laws import DISCRETISATIONS, LAWS

    p.add_argument("scenario", nargs="?", default="paper", help="built-in name or TOML file (default: paper)")
    p.add_argument("--laws", default=",".join(LAWS), help=f"comma-separated laws (default: {','.join(LAWS)})")
    p.add_argument("--disc", default=",".join(DISCRETISATIONS), help=f"comma-separated discretisations (default: {','.join(DISCRETISATIONS)})")
    p.add_argument("--dt", default=None, help="comma-separated sampling periods in s, e.g. 0.01,0.05,0.1 (default: the scenario's)")
    p.add_argument("--duration", default=None, help="override the scenario's duration (s)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a markdown table")
    p.add_argument("--out", default=".", help=f"directory for {FIGURE} (default: current directory)")
    p.add_argument("--jobs", default=None, help="worker processes (default: os.cpu_count())")


def _split(text: str, what: str) -> list[str]:
    items = [s.strip() for s in str(text).split(",")]
    if not items or any(s == "" for s in items):
        raise UsageError(f"{what}: expected a comma-separated list without empty items, got {text!r}")
    out: list[str] = []
    for s in items:
        if s not in out:
            out.append(s)
    return out


def _choices(text: str, what: str, allowed: tuple[str, ...]) -> list[str]:
    items = _split(text, what)
    for s in items:
        if s not in allowed:
            raise UsageError(f"{what}: unknown item {s!r}; expected one of {', '.join(allowed)}")
    return items


def parse_cases(args, sc) -> tuple[list[str], list[str], list[float], float, int]:
    """Validate the list options against scenario ``sc``; UsageError names the bad item."""
    from chatterfree.consensus.laws import DISCRETISATIONS, LAWS

    laws = _choices(args.laws, "--laws", LAWS)
    discs = _choices(args.disc, "--disc", DISCRETISATIONS)
    if args.dt is None:
        dts = [float(sc.dt)]
    else:
        dts = []
        for s in _split(args.dt, "--dt"):
            v = positive(s, "--dt")
            if v not in dts:
                dts.append(v)
    duration = float(sc.duration) if args.duration is None else positive(args.duration, "--duration")
    for dt in dts:
        if round(duration / dt) < 2:
            raise UsageError(f"--dt: {dt:g} s leaves fewer than 2 ticks in {duration:g} s")
    return laws, discs, sorted(dts), duration, jobs(getattr(args, "jobs", None))


# --------------------------------------------------------------------------------------
# one case (runs in a worker process)
def _finite(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def run_case(spec: dict) -> dict:
    """Run one case; spec = {scenario, law, disc, dt, duration, want_v}. Never raises on divergence."""
    from chatterfree.consensus.engine import run_inproc
    from chatterfree.consensus.metrics import steady_window
    from chatterfree.consensus.scenario import load_scenario
    from chatterfree.consensus.summary import build_summary

    base = load_scenario(spec["scenario"])
    sc = replace(base, dt=spec["dt"], duration=spec["duration"], law=replace(base.law, kind=spec["law"], discretisation=spec["disc"]))
    row: dict = {
        "law": spec["law"],
        "discretisation": spec["disc"],
        "dt": spec["dt"],
        "ticks": sc.ticks,
    }
    reached = [0]

    def progress(k: int) -> None:
        reached[0] = k

    t0 = time.perf_counter()
    trace = None
    with np.errstate(all="ignore"):
        try:
            trace = run_inproc(sc, progress=progress)
            s = build_summary(sc, trace, engine="inproc")
        except (OverflowError, FloatingPointError, ZeroDivisionError, ValueError) as exc:
            s = None
            row["error"] = f"{type(exc).__name__} at tick {reached[0]} (t = {reached[0] * sc.dt:g} s): {exc}"
    row["wall_s"] = time.perf_counter() - t0
    if s is None or trace is None:
        row.update(final_error=None, settling_time=None, tv_per_s_v=None, tv_per_s_omega=None, hf_share_v=None,
                   hf_share_omega=None, peak_abs_v=None, peak_abs_omega=None, mean_abs_dv=None, worst_robot=None,
                   steady_window_s=None, diverged=True, converged=False)
        return row
    fe = s["final_formation_error"]
    diverged = not (fe is not None and math.isfinite(fe)) or fe > DIVERGED_M
    tv_v = np.asarray(s["tv_per_s_per_robot"]["v"], dtype=float)
    worst = int(np.nanargmax(tv_v)) if np.isfinite(tv_v).any() else 0
    win = steady_window(trace.ticks, sc.analysis.steady_fraction)
    v = trace.applied[win, worst, 0]
    with np.errstate(all="ignore"):
        dv = np.abs(np.diff(v))
        mean_dv = float(dv.mean()) if dv.size else 0.0
    row.update(
        final_error=_finite(fe),
        settling_time=_finite(s["settling_time"]),
        tv_per_s_v=_finite(s["tv_per_s"]["v"]),
        tv_per_s_omega=_finite(s["tv_per_s"]["omega"]),
        hf_share_v=_finite(s["hf_power_share"]["v"]),
        hf_share_omega=_finite(s["hf_power_share"]["omega"]),
        peak_abs_v=_finite(s["max_abs_v"]),
        peak_abs_omega=_finite(s["max_abs_omega"]),
        mean_abs_dv=_finite(mean_dv),  # mean |v_{k+1} - v_k| of the worst robot in the window
        worst_robot=worst + 1,
        steady_window_s=s["steady_window_s"],
        diverged=bool(diverged),
        converged=bool(not diverged and fe < sc.analysis.settle_tol and s["settling_time"] is not None),
    )
    if spec.get("want_v"):
        t = np.arange(win.start, win.stop, dtype=np.float64) * sc.dt
        row["_v"] = (t, np.asarray(v, dtype=np.float64))
    return row


# --------------------------------------------------------------------------------------
# the chatter-free goal: the default discretisation against the naive explicit one
def evaluate_goal(cases: list[dict], settle_tol: float) -> dict:
    dts = sorted({c["dt"] for c in cases})
    by = {(c["law"], c["discretisation"], c["dt"]): c for c in cases}
    need = [(GOAL_LAW, d, dt) for dt in dts for d in (GOAL_DISC, BASELINE_DISC)]
    missing = [k for k in need if k not in by]
    goal: dict = {"law": GOAL_LAW, "discretisation": GOAL_DISC, "baseline": BASELINE_DISC, "tv_bound": GOAL_TV}
    if missing:
        goal["evaluated"] = False
        goal["reason"] = f"needs law {GOAL_LAW} with discretisations {GOAL_DISC} and {BASELINE_DISC} at every dt"
        return goal
    per_dt = []
    for dt in dts:
        c, b = by[(GOAL_LAW, GOAL_DISC, dt)], by[(GOAL_LAW, BASELINE_DISC, dt)]
        tv = c["tv_per_s_v"]
        tv_ok = (not c["diverged"]) and tv is not None and tv <= GOAL_TV
        ts, tb = c["settling_time"], b["settling_time"]
        ts_ok = (not c["diverged"]) and ts is not None and (tb is None or b["diverged"] or ts <= tb)
        fe, fb = c["final_error"], b["final_error"]
        fe_ok = (not c["diverged"]) and fe is not None and (fb is None or b["diverged"] or fe <= fb)
        per_dt.append({
            "dt": dt,
            "tv_per_s_v": {"value": tv, "bound": GOAL_TV, "pass": bool(tv_ok)},
            "settling_time": {"value": ts, "explicit": tb, "explicit_diverged": b["diverged"], "pass": bool(ts_ok)},
            "final_error": {"value": fe, "explicit": fb, "explicit_diverged": b["diverged"], "pass": bool(fe_ok)},
            "converged": {"value": fe, "tol": settle_tol, "pass": bool(c["converged"])},
        })
    coarse = per_dt[-1]
    goal.update(
        evaluated=True,
        per_dt=per_dt,
        converged_at_coarse_dt={"dt": coarse["dt"], "final_error": coarse["final_error"]["value"], "tol": settle_tol,
                                "pass": coarse["converged"]["pass"]},
    )
    goal["pass"] = bool(all(p[k]["pass"] for p in per_dt for k in ("tv_per_s_v", "settling_time", "final_error"))
                        and goal["converged_at_coarse_dt"]["pass"])
    return goal


# --------------------------------------------------------------------------------------
# output
def _g(x, fmt: str = ".3g", none: str = "—") -> str:
    return none if x is None else format(x, fmt)


def format_markdown(result: dict) -> str:
    lines = [f"### {result['scenario']}: {result['duration']:g} s, steady-state window = last "
             f"{result['steady_fraction']:.3g} of the run, worst robot", ""]
    lines.append("| law | discretisation | dt (s) | final error (m) | settling (s) | TV/s v (m/s²) | TV/s ω (rad/s²) "
                 "| HF share v | peak abs v (m/s) | diverged |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for c in result["cases"]:
        ts = c["settling_time"]
        settle = "—" if c["diverged"] else ("never" if ts is None else f"{ts:.2f}")
        lines.append(
            f"| {c['law']} | {c['discretisation']} | {c['dt']:g} | {_g(c['final_error'])} | {settle} | {_g(c['tv_per_s_v'])} "
            f"| {_g(c['tv_per_s_omega'])} | {_g(c['hf_share_v'], '.2f')} | {_g(c['peak_abs_v'])} | {'**yes**' if c['diverged'] else 'no'} |"
        )
    g = result["goal"]
    lines.append("")
    if not g.get("evaluated"):
        lines.append(f"Chatter-free goal: not evaluated: {g['reason']}.")
    else:
        lines.append(f"Chatter-free goal, {g['law']} + {g['discretisation']} vs {g['baseline']}: **{'PASS' if g['pass'] else 'FAIL'}**")
        lines.append("")
        pf = lambda ok: "pass" if ok else "FAIL"  # noqa: E731
        for p in g["per_dt"]:
            tv, ts, fe, cv = p["tv_per_s_v"], p["settling_time"], p["final_error"], p["converged"]
            tb = "diverged" if ts["explicit_diverged"] else ("never" if ts["explicit"] is None else f"{ts['explicit']:.2f} s")
            fb = "diverged" if fe["explicit_diverged"] else _g(fe["explicit"])
            lines.append(
                f"- dt = {p['dt']:g} s: TV/s(v) = {_g(tv['value'])} ≤ {tv['bound']:g} {pf(tv['pass'])}; "
                f"settling {_g(ts['value'], '.2f')} s vs explicit {tb} {pf(ts['pass'])}; "
                f"final error {_g(fe['value'])} m vs explicit {fb} {pf(fe['pass'])}; "
                f"converged (< {cv['tol']:g} m) {pf(cv['pass'])}"
            )
        c = g["converged_at_coarse_dt"]
        lines.append(f"- converged at the coarsest dt = {c['dt']:g} s: {pf(c['pass'])}")
    errs = [c for c in result["cases"] if c.get("error")]
    for c in errs:
        lines.append(f"- note: {c['law']}/{c['discretisation']} at dt = {c['dt']:g} s stopped: {c['error']}")
    return "\n".join(lines) + "\n"


def plot_chattering(result: dict, traces: dict, path: Path) -> Path:
    """v(t) of the worst robot in the steady-state window; rows = laws, columns = discretisations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    laws, discs = result["laws"], result["discretisations"]
    dt = min(c["dt"] for c in result["cases"])
    by = {(c["law"], c["discretisation"]): c for c in result["cases"] if c["dt"] == dt}
    fig, axes = plt.subplots(len(laws), len(discs), figsize=(4.2 * len(discs), 2.6 * len(laws)), squeeze=False)
    for r, law in enumerate(laws):
        for k, disc in enumerate(discs):
            ax = axes[r][k]
            c = by.get((law, disc))
            tv = traces.get((law, disc))
            if c is None or tv is None or c["diverged"]:
                ax.text(0.5, 0.5, "diverged" if c is not None and c["diverged"] else "no data", ha="center", va="center",
                        transform=ax.transAxes, color="tab:red")
            else:
                t, v = tv
                ax.plot(t, v, lw=0.6, color="tab:blue")
                ax.ticklabel_format(axis="y", useOffset=True, style="sci", scilimits=(-3, 4))
            tvs = "—" if c is None else _g(c["tv_per_s_v"])
            rob = "" if c is None or c.get("worst_robot") is None else f", robot {c['worst_robot']}"
            ax.set_title(f"{law} / {disc}{rob}\nTV/s v = {tvs}", fontsize=9)
            ax.set_xlabel("t (s)")
            ax.set_ylabel("v (m/s)")
            ax.grid(True, lw=0.3)
    fig.suptitle(f"{result['scenario']}: v(t) of the worst robot in the steady state, dt = {dt:g} s")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------
def compare(scenario: str, laws, discs, dts, duration: float, jobs: int, *, progress: bool = False, figure: bool = True):
    """Run every case; return (result dict, {(law, disc): (t, v)} at the smallest dt)."""
    from chatterfree.consensus.scenario import load_scenario

    sc = load_scenario(scenario)
    dmin = min(dts)
    specs = [dict(scenario=scenario, law=l, disc=d, dt=dt, duration=duration, want_v=figure and dt == dmin)
             for l in laws for d in discs for dt in dts]
    # longest first, so the pool finishes together
    order = sorted(range(len(specs)), key=lambda i: -round(duration / specs[i]["dt"]))
    rows: dict[int, dict] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), unit="case", leave=False)
    try:
        if jobs == 1:
            for i in order:
                rows[i] = run_case(specs[i])
                if bar is not None:
                    bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=min(jobs, len(specs))) as pool:
                futs = {pool.submit(run_case, specs[i]): i for i in order}
                for f in as_completed(futs):
                    rows[futs[f]] = f.result()
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    cases = [rows[i] for i in range(len(specs))]
    traces = {}
    for c in cases:
        v = c.pop("_v", None)
        if v is not None:
            traces[(c["law"], c["discretisation"])] = v
    result = {
        "scenario": sc.name,
        "source": scenario,
        "duration": duration,
        "steady_fraction": sc.analysis.steady_fraction,
        "settle_tol": sc.analysis.settle_tol,
        "gamma": sc.law.gamma,
        "gains": {"u1": list(sc.law.u1), "u2": list(sc.law.u2)},
        "laws": list(laws),
        "discretisations": list(discs),
        "dts": list(dts),
        "diverged_above_m": DIVERGED_M,
        "cases": cases,
    }
    result["goal"] = evaluate_goal(cases, sc.analysis.settle_tol)
    return result, traces


def cmd_compare(args) -> int:
    from chatterfree.consensus.scenario import load_scenario
    from chatterfree.runtime.files import prepare_out_dir

    sc = load_scenario(args.scenario)
    if sc.law.user is not None:  # the cases swap the built-in law and its scheme; a user class has neither
        raise UsageError(f"compare varies the built-in laws (kind, discretisation), but {sc.name!r} has a python law "
                         f"({sc.law.user.entry}): start from a scenario with a built-in law")
    laws, discs, dts, duration, jobs = parse_cases(args, sc)
    out = prepare_out_dir(args.out if getattr(args, "out", None) else ".")
    t0 = time.perf_counter()
    result, traces = compare(args.scenario, laws, discs, dts, duration, jobs, progress=sys.stdout.isatty())
    result["wall_s"] = time.perf_counter() - t0
    result["jobs"] = jobs
    fig = plot_chattering(result, traces, out / FIGURE)
    result["figure"] = str(fig)
    if args.json:
        print(json.dumps(json_safe(result), indent=2, allow_nan=False))
    else:
        sys.stdout.write(format_markdown(result))
    sys.stderr.write(f"wrote {fig} ({len(result['cases'])} cases in {result['wall_s']:.1f} s on {jobs} workers)\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Standalone entry point: ``python -m chatterfree.orchestrator.analysis.compare [SCENARIO] ...``."""
    from chatterfree.consensus.graph import GraphError
    from chatterfree.consensus.laws import LawError
    from chatterfree.consensus.scenario import ScenarioError

    ap = argparse.ArgumentParser(prog="chatterfree compare", description="compare laws x discretisations x dt on one scenario")
    _add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        return cmd_compare(args)
    except (UsageError, ScenarioError, GraphError, LawError) as exc:
        sys.stderr.write(f"chatterfree compare: error: {exc}\n")
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
