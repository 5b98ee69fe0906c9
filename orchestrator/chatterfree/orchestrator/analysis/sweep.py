"""``chatterfree sweep``: parameter grids and Monte Carlo seeds over a scenario, locally or on Dask.

    chatterfree sweep paper --set law.gamma=0.3:0.9:7 --set topology.loss.model=bernoulli \\
        --set topology.loss.p=0,0.2,0.4 --seeds 20 --engine vectorized --out runs/sweep

* Every ``--set KEY=VALUES`` is a dotted scenario key (``law.u2.beta``, ``topology.loss.p``,
  ``robots[2].pin``, ``dt``, ...) with a comma list or a range ``start:stop:count``. The
  options make a full grid; ``--seeds N`` repeats every point with N consecutive link-loss
  seeds from the scenario's own. Each run's scenario is made by
  :func:`scenario.with_changes`, and all of them are loaded (and, for the vectorised engine,
  checked) before anything runs: one bad value refuses the whole sweep with exit 2.
* A task is a pure function, :func:`run_task` (scenario TOML text, engine) -> summary dict,
  so a point gives the same row on a local process pool and on a Dask cluster.
* Rows are appended to ``results.csv`` as runs finish (an interrupted sweep keeps every
  finished row); ``--resume`` skips every run already in it. A run is identified by the
  hash of its scenario text, so a changed base scenario is never mistaken for a done one.
* At the end: ``results.parquet`` (if pyarrow is installed), ``sweep.json`` (command,
  machine, counts) and ``sweep.png`` (each metric against the swept parameter: median and
  10-90 % band across seeds; a heat map for two numeric parameters).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import re
import signal
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from chatterfree.runtime import exits
from chatterfree.runtime.exits import UsageError

ENGINES = ("inproc", "vectorized", "cosim")
MAX_RUNS = 100_000
MAX_VALUES = 10_000
MAX_SEEDS = 10_000
MAX_SET_TEXT = 100_000
COSIM_TIMEOUT_S = 120.0  # plus 0.05 s per tick: one co-simulation run's budget
RESULTS = "results.csv"
METRICS = ("completed", "final_formation_error", "settling_time", "tv_per_s_v", "tv_per_s_omega", "max_abs_v",
           "max_abs_omega", "missed_controls", "ticks", "trajectory_sha256")


# ------------------------------------------------------------------------------ the grid
@dataclass(frozen=True)
class Sweep:
    key: str
    values: tuple[Any, ...]


def _toml_value(item: str) -> Any:
    """One VALUES item as a TOML value (0.5, 3, true, "x", [1, 2]); a bare word is a string."""
    try:
        return tomllib.loads(f"v = {item}")["v"]
    except tomllib.TOMLDecodeError:
        if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.+-]*", item):
            return item
        raise UsageError(f"value {item!r} is neither a TOML value nor a bare word") from None


def _split_top(text: str) -> list[str]:
    """Split at commas outside brackets and quotes."""
    parts: list[str] = []
    cur: list[str] = []
    depth, quote = 0, ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur).strip())
    return parts


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def parse_set(text: str) -> Sweep:
    """``KEY=VALUES`` with VALUES a comma list or ``start:stop:count`` (count values, ends included)."""
    from chatterfree.consensus.scenario import ScenarioError, parse_key

    if len(text) > MAX_SET_TEXT or "=" not in text:
        raise UsageError(f"--set {text[:80]!r}: expected KEY=VALUES, e.g. law.gamma=0.3,0.5 or topology.loss.p=0:0.6:13")
    key, _, spec = text.partition("=")
    key, spec = key.strip(), spec.strip()
    try:
        parse_key(key)
    except ScenarioError as exc:
        raise UsageError(f"--set {text}: {exc}") from None
    m = re.fullmatch(rf"({_NUM}):({_NUM}):(\d+)", spec)
    if m:
        start, stop, count = m.group(1), m.group(2), int(m.group(3))
        if not 1 <= count <= MAX_VALUES:
            raise UsageError(f"--set {key}: count {count}: expected 1..{MAX_VALUES}")
        ints = all(re.fullmatch(r"[-+]?\d+", s) for s in (start, stop))
        a, b = float(start), float(stop)
        if count == 1:
            vals: list[Any] = [int(start) if ints else a]
        else:
            step = (b - a) / (count - 1)
            vals = [float(f"{a + i * step:.12g}") for i in range(count)]  # 12 digits: 0.15, not 0.15000000000000002
            if ints and all(v == int(v) for v in vals):
                vals = [int(v) for v in vals]
    else:
        items = _split_top(spec)
        if not spec or any(not it for it in items):
            raise UsageError(f"--set {key}: empty value in {spec!r}")
        if len(items) > MAX_VALUES:
            raise UsageError(f"--set {key}: {len(items)} values: at most {MAX_VALUES}")
        vals = [_toml_value(it) for it in items]
    return Sweep(key, tuple(vals))


@dataclass(frozen=True)
class Run:
    index: int
    point: int
    params: tuple[tuple[str, Any], ...]
    seed: int
    text: str

    @property
    def run_id(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


def plan_runs(base_text: str, origin: str, sweeps: list[Sweep], seeds: int | None, engine: str) -> list[Run]:
    """Every run of the grid x seeds, each scenario loaded (and checked for the engine).

    Raises UsageError naming the key and value of the first point the loader refuses.
    """
    from chatterfree.consensus.scenario import ScenarioError, parse_scenario, with_changes

    keys = [s.key for s in sweeps]
    if len(set(keys)) != len(keys):
        raise UsageError(f"--set: key {next(k for k in keys if keys.count(k) > 1)!r} is given twice")
    if seeds is not None and "seed" in keys:
        raise UsageError("--seeds N and --set seed=... both choose the seed: use one")
    base = parse_scenario(base_text, origin)
    seed_list = [base.seed + i for i in range(seeds)] if seeds else [None]
    total = math.prod(len(s.values) for s in sweeps) * len(seed_list)
    if total > MAX_RUNS:
        raise UsageError(f"{total} runs: a sweep is at most {MAX_RUNS} runs")
    runs: list[Run] = []
    for point, combo in enumerate(itertools.product(*(s.values for s in sweeps))):
        params = dict(zip(keys, combo))
        for seed in seed_list:
            changes = dict(params) if seed is None else {**params, "seed": seed}
            try:
                sc = with_changes(base_text, changes, origin)
            except ScenarioError as exc:
                raise UsageError(_blame(base_text, origin, changes, exc)) from None
            if engine == "vectorized" and seed == seed_list[0]:
                from chatterfree.consensus.vectorized import unsupported_reasons

                why = unsupported_reasons(sc)
                if why:
                    raise UsageError(f"--engine vectorized cannot run the point {_fmt_params(params)} exactly: {'; '.join(why)}"
                                     " (use --engine inproc)")
            runs.append(Run(len(runs), point, tuple(params.items()), sc.seed, sc.source))
    return runs


def _blame(base_text: str, origin: str, changes: dict[str, Any], exc: Exception) -> str:
    """The loader's message, led by the one --set value it refuses on its own (if any)."""
    from chatterfree.consensus.scenario import ScenarioError, with_changes

    for key, value in changes.items():
        try:
            with_changes(base_text, {key: value}, origin)
        except ScenarioError as alone:
            return f"--set {key}: value {value!r} is refused: {alone}"
    return f"the point {_fmt_params(changes)} is refused: {exc}"


def _fmt_params(params: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in params.items())


# ------------------------------------------------------------------------------ the task
def run_task(text: str, engine: str) -> dict[str, Any]:
    """Run one scenario (TOML text) with one engine; its summary dict (wall time in ``wall_s``).

    A pure function of its arguments, so every executor gives the same summary.
    """
    from chatterfree.consensus.scenario import parse_scenario

    sc = parse_scenario(text, "<sweep>")
    t0 = time.perf_counter()
    if engine == "cosim":
        summary = _run_cosim(text, sc.ticks)
    else:
        from chatterfree.consensus.summary import build_summary

        if engine == "vectorized":
            from chatterfree.consensus.vectorized import run_vectorized as run
        elif engine == "inproc":
            from chatterfree.consensus.engine import run_inproc as run
        else:
            raise ValueError(f"unknown engine {engine!r}")
        summary = build_summary(sc, run(sc), engine=engine)
    summary["wall_s"] = time.perf_counter() - t0
    return summary


def _run_cosim(text: str, ticks: int) -> dict[str, Any]:
    """``chatterfree run`` (co-simulation, no MCAP, no figures) in a temporary directory; a run
    out of time or interrupted is stopped (its launcher stops the swarm) and raises."""
    from chatterfree.orchestrator.launch.harness import run_cosim

    with tempfile.TemporaryDirectory(prefix="chatterfree-sweep-") as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(text)
        res = run_cosim(path, Path(tmp) / "out", "--engine", "cosim", "--no-record", "--no-figures", "--quiet",
                        timeout=COSIM_TIMEOUT_S + 0.05 * ticks)
        if res.summary is None:
            raise RuntimeError(f"chatterfree run exited {res.exit_code} without a summary: {res.last_line()}")
        summary = res.summary
        summary["exit_code"] = res.exit_code
        return summary


def safe_task(item: tuple[int, str, str]) -> tuple[int, dict[str, Any] | None, str]:
    """(run index, summary or None, error line): a task that never raises."""
    index, text, engine = item
    try:
        return index, run_task(text, engine), ""
    except Exception as exc:  # noqa: BLE001 - a failed run becomes a row, the sweep goes on
        return index, None, " ".join(f"{type(exc).__name__}: {exc}".split())[:500]


def _worker_init() -> None:
    """Pool workers leave Ctrl-C to the sweep process and turn SIGTERM into a clean exit."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def stop(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)


# ------------------------------------------------------------------------------ executors
def run_local(items: list[tuple[int, str, str]], workers: int) -> Iterator[tuple[int, dict[str, Any] | None, str]]:
    """Results in the order runs finish, from a pool of ``workers`` processes."""
    if workers == 1:
        for item in items:
            yield safe_task(item)
        return
    ctx = multiprocessing.get_context("spawn")
    pool = ctx.Pool(workers, initializer=_worker_init)
    try:
        yield from pool.imap_unordered(safe_task, items, chunksize=1)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def run_dask(items: list[tuple[int, str, str]], address: str, window: int) -> Iterator[tuple[int, dict[str, Any] | None, str]]:
    """Results in the order runs finish, from the Dask cluster at ``address``."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise UsageError("--dask needs the dask extra: pip install 'chatterfree[dask]'") from None
    try:
        client = Client(address, timeout=30)
    except (OSError, TimeoutError) as exc:
        raise UsageError(f"--dask {address}: cannot reach the scheduler ({exc})") from None
    try:
        todo = iter(items)
        futures = [client.submit(safe_task, item, pure=False) for item in itertools.islice(todo, window)]
        queue = as_completed(futures)
        for fut in queue:
            yield fut.result()
            nxt = next(todo, None)
            if nxt is not None:
                queue.add(client.submit(safe_task, nxt, pure=False))
    finally:
        client.close()


# ------------------------------------------------------------------------------ rows
def columns(keys: list[str]) -> list[str]:
    return ["run", "point", *keys, "seed", "engine", "status", *METRICS, "wall_s", "run_id", "error"]


def status_of(summary: dict[str, Any] | None) -> str:
    """failed (no summary), degraded (a co-simulation that lost controls or robots: exit 3), or ok."""
    if summary is None:
        return "failed"
    if summary.get("exit_code") == 3 or (summary.get("missed_controls") or {}).get("count"):
        return "degraded"
    return "ok"


def make_row(run: Run, engine: str, summary: dict[str, Any] | None, error: str) -> dict[str, Any]:
    row: dict[str, Any] = {"run": run.index, "point": run.point, **dict(run.params), "seed": run.seed, "engine": engine,
                           "status": status_of(summary), "run_id": run.run_id, "error": error}
    if summary is not None:
        tv = summary.get("tv_per_s") or {}
        row.update(completed=bool(summary.get("completed", True)), final_formation_error=summary.get("final_formation_error"),
                   settling_time=summary.get("settling_time"), tv_per_s_v=tv.get("v"), tv_per_s_omega=tv.get("omega"),
                   max_abs_v=summary.get("max_abs_v"), max_abs_omega=summary.get("max_abs_omega"),
                   missed_controls=(summary.get("missed_controls") or {}).get("count"), ticks=summary.get("ticks"),
                   trajectory_sha256=summary.get("trajectory_sha256"), wall_s=summary.get("wall_s"))
    return row


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def read_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)


def _num(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


# ------------------------------------------------------------------------------ figure
LOG_CAP = 1e6  # log panels draw larger values (diverged runs) at this level, marked
PLOTTED = (("converged", "convergence rate (settled)", False), ("settling_time", "settling time [s]", False),
           ("final_formation_error", "final formation error [m]", True), ("tv_per_s_v", "TV/s of v", True))


def plot_sweep(rows: list[dict[str, str]], sweeps: list[Sweep], path: Path, title: str) -> None:
    """Each metric against the swept parameter(s): median and 10-90 % band across the runs
    of a point; lines per value of a second parameter with few values, else a heat map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    dims = [s for s in sweeps if len(s.values) > 1]
    ok = [r for r in rows if r.get("status") in ("ok", "degraded")]  # a degraded co-simulation is a measurement too

    def label(v: Any) -> str:
        return _cell(v) if not isinstance(v, float) else f"{v:g}"

    def metric(r: dict[str, str], name: str) -> float:
        if name == "converged":
            return 1.0 if r.get("settling_time") not in (None, "") else 0.0
        return _num(r.get(name))

    def groups(key_dims: list[Sweep]) -> dict[tuple[str, ...], list[dict[str, str]]]:
        out: dict[tuple[str, ...], list[dict[str, str]]] = {}
        for r in ok:
            out.setdefault(tuple(r.get(d.key, "") for d in key_dims), []).append(r)
        return out

    def numeric(s: Sweep) -> bool:
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in s.values)

    fig, axes = plt.subplots(1, len(PLOTTED), figsize=(4.2 * len(PLOTTED), 3.6), squeeze=False)
    if len(dims) >= 2 and numeric(dims[0]) and numeric(dims[1]) and len(dims[1].values) > 4:
        hx, yd = dims[0], dims[1]
        g = groups([hx, yd])
        for ax, (name, text, log) in zip(axes[0], PLOTTED):
            grid = np.full((len(yd.values), len(hx.values)), np.nan)
            for i, yv in enumerate(yd.values):
                for j, xv in enumerate(hx.values):
                    vals = [metric(r, name) for r in g.get((_cell(xv), _cell(yv)), [])]
                    vals = [v for v in vals if not math.isnan(v)]
                    if vals:
                        grid[i, j] = np.median(vals)
            shown = np.log10(grid) if log else grid
            im = ax.imshow(shown, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(hx.values)), [label(v) for v in hx.values], rotation=45, fontsize=7)
            ax.set_yticks(range(len(yd.values)), [label(v) for v in yd.values], fontsize=7)
            ax.set_xlabel(hx.key)
            ax.set_ylabel(yd.key)
            ax.set_title(("log10 " if log else "") + "median " + text, fontsize=9)
            fig.colorbar(im, ax=ax)
    else:
        xd: Sweep | None = dims[0] if dims else None
        series_dim: Sweep | None = dims[1] if len(dims) >= 2 else None
        if xd is not None and series_dim is not None and len(xd.values) <= 4 < len(series_dim.values):
            xd, series_dim = series_dim, xd
        xs: list[Any] = list(xd.values) if xd else [None]
        pos = [float(v) for v in xs] if xd and numeric(xd) else [float(i) for i in range(len(xs))]
        series = list(series_dim.values) if series_dim else [None]
        for ax, (name, text, log) in zip(axes[0], PLOTTED):
            capped = False
            for sv in series:
                med, lo, hi, px = [], [], [], []
                for xv, p in zip(xs, pos):
                    vals = [metric(r, name) for r in ok
                            if (xd is None or r.get(xd.key) == _cell(xv)) and (series_dim is None or r.get(series_dim.key) == _cell(sv))]
                    vals = [v for v in vals if not math.isnan(v)]
                    if vals:
                        px.append(p)
                        med.append(float(np.median(vals)))
                        lo.append(float(np.percentile(vals, 10)))
                        hi.append(float(np.percentile(vals, 90)))
                tag = None if series_dim is None else f"{series_dim.key} = {label(sv)}"
                over = [p for p, m in zip(px, med) if log and m > LOG_CAP]
                if log:
                    med, lo, hi = ([min(v, LOG_CAP) for v in vs] for vs in (med, lo, hi))
                line = ax.plot(px, med, "o-", ms=3, label=tag)[0]
                if over:
                    ax.plot(over, [LOG_CAP] * len(over), "^", ms=8, color=line.get_color())
                    capped = True
                if name != "converged":
                    ax.fill_between(px, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
            if xd is not None and not numeric(xd):
                ax.set_xticks(pos, [label(v) for v in xs], rotation=30, fontsize=7)
            elif xd is not None and min(pos) > 0 and max(pos) >= 20 * min(pos):
                ax.set_xscale("log")  # a parameter over decades (dt, gains)
            ax.set_xlabel(xd.key if xd else "")
            ax.set_title(text + (f" (^: > {LOG_CAP:g}, diverged)" if capped else ""), fontsize=9)
            if log:
                ax.set_yscale("log")
            if name == "converged":
                ax.set_ylim(-0.05, 1.05)
            ax.grid(alpha=0.3)
            if series_dim is not None and name == "converged":
                ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------ command
def add_sweep_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("sweep", help="run a scenario over a grid of parameters and seeds; results.csv, sweep.png")
    p.add_argument("scenario", help="built-in name or TOML file")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUES",
                   help="dotted scenario key and its values: a comma list (0.3,0.5) or start:stop:count (repeatable: a grid)")
    p.add_argument("--seeds", type=_count("--seeds", MAX_SEEDS), default=None, metavar="N",
                   help="repeat every point with N link-loss seeds (the scenario's seed and the N-1 after it)")
    p.add_argument("--engine", default="vectorized", choices=ENGINES, help="engine of every run (default vectorized)")
    p.add_argument("--workers", type=_count("--workers", 1024), default=None, metavar="W",
                   help="local worker processes (default: the CPU count; cosim: one per two cores)")
    p.add_argument("--dask", default=None, metavar="tcp://HOST:PORT", help="run the tasks on this Dask scheduler instead")
    p.add_argument("--out", default=None, help="output directory (default: runs/sweep-<scenario>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out: skip every run already in results.csv")
    p.add_argument("--no-plot", action="store_true", help="do not draw sweep.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _count(name: str, most: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            val = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if not 1 <= val <= most:
            raise argparse.ArgumentTypeError(f"{name} must be in 1..{most}, got {val}")
        return val

    return parse


def _typed(cells: list[str]) -> list[Any]:
    """A results.csv column for parquet: numbers as floats, true/false as bools, else text."""
    filled = [c for c in cells if c != ""]
    if filled and all(c in ("True", "False") for c in filled):
        return [None if c == "" else c == "True" for c in cells]
    try:
        return [None if c == "" else float(c) for c in cells]
    except ValueError:
        return [None if c == "" else c for c in cells]


def command_line(args: argparse.Namespace, workers: int) -> str:
    """The sweep as one command line (what sweep.json records)."""
    import shlex

    parts = ["chatterfree", "sweep", args.scenario, *itertools.chain.from_iterable(("--set", s) for s in args.sets)]
    if args.seeds:
        parts += ["--seeds", str(args.seeds)]
    parts += ["--engine", args.engine]
    parts += ["--dask", args.dask] if args.dask else ["--workers", str(workers)]
    if args.out:
        parts += ["--out", args.out]
    return " ".join(shlex.quote(p) for p in parts)


def cmd_sweep(args: argparse.Namespace) -> int:
    from chatterfree.consensus.scenario import load_scenario
    from chatterfree.runtime.files import prepare_out_dir, write_json

    from .bench import machine_info

    t_start = time.time()
    t0 = time.perf_counter()
    base = load_scenario(args.scenario)
    sweeps = [parse_set(s) for s in args.sets]
    if args.dask and args.workers:
        raise UsageError("--workers is for the local pool; the Dask cluster has its own workers")
    if args.dask and not re.fullmatch(r"(tcp|tls|ws|wss|inproc)://\S{1,200}", args.dask):
        raise UsageError(f"--dask {args.dask!r}: expected a scheduler address such as tcp://HOST:8786")
    runs = plan_runs(base.source, base.origin, sweeps, args.seeds, args.engine)
    keys = [s.key for s in sweeps]
    out = prepare_out_dir(args.out or f"runs/sweep-{base.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    results = out / RESULTS
    header = columns(keys)
    done: dict[str, dict[str, str]] = {}
    if results.exists() and results.stat().st_size > 0:
        if not args.resume:
            raise UsageError(f"{results} exists: pass --resume to continue that sweep, or choose another --out")
        old_header, old_rows = read_rows(results)
        if old_header != header:
            raise UsageError(f"{results} has the columns of another sweep ({', '.join(old_header[:6])}, ...): choose another --out")
        done = {r["run_id"]: r for r in old_rows}
    pending = [r for r in runs if r.run_id not in done]
    cpus = os.cpu_count() or 1
    workers = args.workers or (max(1, cpus // 2) if args.engine == "cosim" else cpus)
    if args.engine == "cosim":
        workers = min(workers, max(1, cpus // 2))  # a swarm is many processes: one per two cores
    workers = max(1, min(workers, len(pending) or 1))
    executor = f"dask {args.dask}" if args.dask else f"local pool of {workers}"
    sys.stderr.write(f"sweep: {len(runs)} runs ({len(runs) - len(pending)} already in {results.name}), {args.engine} engine, {executor}\n")
    sys.stderr.flush()

    from tqdm import tqdm

    failed = 0
    finished = 0
    new_file = not results.exists() or results.stat().st_size == 0
    by_index = {r.index: r for r in pending}
    items = [(r.index, r.text, args.engine) for r in pending]
    bar = tqdm(total=len(pending), unit="run", desc="sweep", disable=args.quiet or not sys.stderr.isatty(), file=sys.stderr)
    try:
        with results.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=header)
            if new_file:
                writer.writeheader()
                f.flush()
            source = run_dask(items, args.dask, window=4 * 64) if args.dask else run_local(items, workers)
            for index, summary, error in source:
                row = make_row(by_index[index], args.engine, summary, error)
                writer.writerow({k: _cell(row.get(k)) for k in header})
                f.flush()
                finished += 1
                failed += summary is None
                bar.update(1)
                bar.set_postfix(failed=failed)
    finally:
        bar.close()
    wall = time.perf_counter() - t0

    _, rows = read_rows(results)
    written = ["results.csv"]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.table({name: _typed([r.get(name, "") for r in rows]) for name in header})
        pq.write_table(table, out / "results.parquet")
        written.append("results.parquet")
    except ImportError:
        pass
    info = {
        "command": command_line(args, workers),
        "scenario": base.name, "origin": base.origin, "engine": args.engine, "executor": executor,
        "sets": {s.key: list(s.values) for s in sweeps}, "seeds": args.seeds,
        "runs": len(runs), "skipped": len(runs) - len(pending), "ran": finished, "failed": failed,
        "started_unix": t_start, "wall_s": wall, "machine": machine_info(),
    }
    if args.resume and (out / "sweep.json").exists():
        try:
            info["previous"] = json.loads((out / "sweep.json").read_text())  # the sessions before this one
        except (OSError, ValueError):
            pass
    write_json(out / "sweep.json", info)
    written.append("sweep.json")
    if not args.no_plot and rows:
        title = f"{base.name}: {len(runs)} runs ({args.engine})" + (f", {args.seeds} seeds per point" if args.seeds else "")
        plot_sweep(rows, sweeps, out / "sweep.png", title)
        written.append("sweep.png")
    print(f"sweep {base.name}: {len(runs)} runs, {len(runs) - len(pending)} skipped, {finished} ran, {failed} failed in {wall:.1f} s; "
          f"wrote {', '.join(str(out / w) for w in written)}")
    sys.stdout.flush()
    return exits.DEGRADED if failed else exits.OK
