"""What mutual TLS plus access control costs the tick rate: the same ring scenario, run by
``chatterfree run`` alternately without and with ``--secure``, on the same machine in one session.

    python -m chatterfree.orchestrator.launch.tlscost --robots 4 16 --repeats 4 --out runs/tlscost

Prints one line per run and a table of medians (ticks/s from each run's summary.json; no MCAP
log is written, so that the transport is what differs). A benchmark, never a test.
"""

from __future__ import annotations

import argparse
import os
import statistics
from pathlib import Path

from chatterfree.orchestrator.analysis.benchcosim import ring_scenario_toml

from .harness import run_cosim


def run_once(toml: Path, out: Path, secure: bool) -> dict:
    res = run_cosim(toml, out, "--quiet", "--no-figures", "--no-record", *(["--secure"] if secure else []), timeout=1800)
    summary = res.summary or {}
    return {"secure": secure, "exit_code": res.exit_code, "ticks_per_s": summary.get("ticks_per_s"),
            "missed": (summary.get("missed_controls") or {}).get("count"), "hash": summary.get("trajectory_sha256"),
            "load_1min": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--repeats", type=int, default=4, help="runs per mode and robot count (alternating)")
    ap.add_argument("--ticks", type=int, default=2000, help="ticks per run (dt = 0.01 s)")
    ap.add_argument("--out", type=Path, default=Path("runs/tlscost"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows: dict[tuple[int, bool], list[dict]] = {}
    for n in args.robots:
        toml = args.out / f"ring-{n}.toml"
        toml.write_text(ring_scenario_toml(n, args.ticks * 0.01))
        for rep in range(args.repeats):
            for secure in (False, True) if rep % 2 == 0 else (True, False):
                res = run_once(toml, args.out / f"n{n}-{'secure' if secure else 'plain'}-{rep}", secure)
                rows.setdefault((n, secure), []).append(res)
                print(f"N={n:3d} {'secure' if secure else 'plain '} run {rep}: {res['ticks_per_s'] or 0:7.0f} ticks/s "
                      f"(exit {res['exit_code']}, missed {res['missed']}, load {res['load_1min']:.2f})", flush=True)
    print("\n| N | plain ticks/s (median, range) | secure ticks/s (median, range) | secure / plain |")
    print("|---|---|---|---|")
    for n in args.robots:
        plain: list[float] = [r["ticks_per_s"] for r in rows[(n, False)] if r["ticks_per_s"]]
        tls: list[float] = [r["ticks_per_s"] for r in rows[(n, True)] if r["ticks_per_s"]]
        hashes = {r["hash"] for r in rows[(n, False)] + rows[(n, True)]}
        if not plain or not tls:
            print(f"| {n} | – | – | – |")
            continue
        mp, ms = statistics.median(plain), statistics.median(tls)
        print(f"| {n} | {mp:.0f} ({min(plain):.0f}-{max(plain):.0f}) | {ms:.0f} ({min(tls):.0f}-{max(tls):.0f}) | "
              f"{ms / mp:.2f} |" + ("" if len(hashes) == 1 else " (hashes differ!)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
