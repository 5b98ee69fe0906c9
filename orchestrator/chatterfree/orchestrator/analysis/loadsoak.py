"""Load soak (not a test): co-simulations of ``paper`` on a machine kept busy by CPU hogs.

    python -m chatterfree.orchestrator.analysis.loadsoak [--runs 30] [--hogs 6] [--duration 60] [--out DIR]

Each run alternates between recording (MCAP) and ``--no-record``; every one must complete with
the in-process trajectory hash. The hogs are busy loops, by default three per core. Prints
one line per run and a verdict; exit 0 only if every run matched.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.scenario import load_scenario, parse_scenario, with_changes
from chatterfree.consensus.trace import trajectory_sha256
from chatterfree.orchestrator.launch.harness import run_cosim


def _burn(stop_at: float) -> None:
    x = 0
    while time.time() < stop_at:
        x += 1


@dataclass
class SoakRun:
    index: int
    record: bool
    exit_code: int
    completed: bool
    sha_matches: bool
    ticks_per_s: float | None
    wall_s: float
    load_1min: float  # the machine's load average when the run ended

    def line(self) -> str:
        return (f"run {self.index:2d} ({'record' if self.record else 'no-record'}): exit {self.exit_code}, completed "
                f"{self.completed}, hash {'matches' if self.sha_matches else 'DIFFERS'}, {self.ticks_per_s or 0:.0f} ticks/s, "
                f"{self.wall_s:.1f} s, load {self.load_1min:.1f}")


class Hogs:
    """``count`` busy processes until :meth:`stop` (or ``limit_s``, whichever comes first)."""

    def __init__(self, count: int, limit_s: float) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.procs = [ctx.Process(target=_burn, args=(time.time() + limit_s,), daemon=True) for _ in range(count)]
        for p in self.procs:
            p.start()

    def stop(self) -> None:
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            p.join(10)

    def __enter__(self) -> Hogs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def scenario_file(duration: float, out: Path) -> Path:
    path = out / f"paper-{duration:g}s.toml"
    path.write_text(with_changes(load_scenario("paper"), {"duration": duration}).source)
    return path


def soak(runs: int, hogs: int, duration: float, out: Path, *, timeout_s: float = 900.0,
         on_run: Callable[[SoakRun], None] | None = None) -> list[SoakRun]:
    """``runs`` co-simulations under ``hogs`` busy processes; the results, one per run
    (``on_run`` is told each as it ends)."""
    out.mkdir(parents=True, exist_ok=True)
    path = scenario_file(duration, out)
    ref = trajectory_sha256(run_inproc(parse_scenario(path.read_text(), str(path))).poses)
    results = []
    with Hogs(hogs, limit_s=runs * timeout_s):
        for i in range(runs):
            record = i % 2 == 0
            dest = out / f"run-{i}"
            t0 = time.monotonic()
            res = run_cosim(path, dest, "--quiet", "--no-figures", *([] if record else ["--no-record"]), timeout=timeout_s)
            wall = time.monotonic() - t0
            dest.mkdir(parents=True, exist_ok=True)
            (dest / "console.txt").write_text(res.stdout + res.stderr)  # what the run said, for a failed one
            s = res.summary or {}
            results.append(SoakRun(i, record, res.exit_code, bool(s.get("completed")), s.get("trajectory_sha256") == ref,
                                   s.get("ticks_per_s"), wall, os.getloadavg()[0]))
            if on_run is not None:
                on_run(results[-1])
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m chatterfree.orchestrator.analysis.loadsoak", description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--hogs", type=int, default=3 * (os.cpu_count() or 2), help="busy processes (default: 3 per core)")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of sim time of each paper run (default 60)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="chatterfree-loadsoak-"))
    t0 = time.monotonic()
    results = soak(args.runs, args.hogs, args.duration, out, on_run=lambda r: print(r.line(), flush=True))
    good = sum(r.exit_code == 0 and r.completed and r.sha_matches for r in results)
    print(f"load soak: {good}/{len(results)} runs complete with the in-process hash under {args.hogs} CPU hogs, "
          f"{time.monotonic() - t0:.0f} s in all (outputs in {out})")
    return 0 if good == len(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
