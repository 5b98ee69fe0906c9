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

The parts: the grid (:mod:`.sweepgrid`), the tasks and their executors (:mod:`.sweepexec`),
the rows (:mod:`.sweepresults`) and the figure (:mod:`.sweepplot`); this module is the command.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import re
import sys
import time
from typing import Any

from chatterfree.orchestrator.argtypes import positive_int
from chatterfree.runtime import exits
from chatterfree.runtime.exits import UsageError

from .sweepexec import ENGINES, run_dask, run_local
from .sweepgrid import parse_set, plan_runs
from .sweepplot import plot_sweep
from .sweepresults import RESULTS, _cell, _typed, columns, make_row, read_rows

MAX_SEEDS = 10_000


def add_sweep_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("sweep", help="run a scenario over a grid of parameters and seeds; results.csv, sweep.png")
    p.add_argument("scenario", help="built-in name or TOML file")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUES",
                   help="dotted scenario key and its values: a comma list (0.3,0.5) or start:stop:count (repeatable: a grid)")
    p.add_argument("--seeds", type=positive_int("--seeds", MAX_SEEDS), default=None, metavar="N",
                   help="repeat every point with N link-loss seeds (the scenario's seed and the N-1 after it)")
    p.add_argument("--engine", default="vectorized", choices=ENGINES, help="engine of every run (default vectorized)")
    p.add_argument("--workers", type=positive_int("--workers", 1024), default=None, metavar="W",
                   help="local worker processes (default: the CPU count; cosim: one per two cores)")
    p.add_argument("--dask", default=None, metavar="tcp://HOST:PORT", help="run the tasks on this Dask scheduler instead")
    p.add_argument("--out", default=None, help="output directory (default: runs/sweep-<scenario>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out: skip every run already in results.csv")
    p.add_argument("--no-plot", action="store_true", help="do not draw sweep.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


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

    from .benchreport import machine_info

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
