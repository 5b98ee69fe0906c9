"""``chatterfree bench [--quick] [--big] [--json] [--out DIR]``: how fast the co-simulation can go here.

One run measures

(a) the round trip: a bare Zenoh put and echo with the co-simulation's transport config (this
    process is the router; clients on TCP loopback; a msgpack state message as payload),
    between two OS processes (router <-> client echo: the RTT) and, for reference, through a
    third (client -> router -> client echo -> router -> client);
(b) the lockstep floor for every N (:mod:`.floor`): a bare world + N followers + leader on
    zenoh-python with the real tick's messages and sizes and nothing else;
(c) the co-simulation's lockstep rate for N followers on a ring with robot 1 pinned
    (circle leader, chained formation, generated scenario), without and with the MCAP
    recording: ticks/s (median of the repeats), × floor (its ticks/s over the floor's of the
    same N), tick period / RTT, missed controls and CPU time per agent per tick. The CPU of
    each role process is sampled from /proc (psutil) while it runs; the run's window is
    [t_done - wall_s, t_done], where t_done is when this process received the world's
    ``done`` and wall_s is the world's own loop time, so start-up and shutdown are excluded;
(d) start-up: ``chatterfree run paper`` from the command to its exit, split into spawning,
    the router, the processes' liveliness tokens, the world's handshake, the ticks and the
    shutdown; and what one role process costs to start (CPU, modules imported);
(e) with ``--big``: ring runs of N = 128 and 256 (1 s simulated): start-up, peak memory
    (RSS and PSS summed over all processes), ticks/s, missed controls;
(f) the in-process engines: the per-agent reference ``run_inproc`` and the vectorised
    ``run_vectorized``, ticks/s and agent-ticks/s for N = 4, 64, 1024.

The 1-minute load average is recorded before and after every measurement (bench.json), since
on a shared machine every rate is a lower bound. It prints a markdown table (or JSON with
--json) and writes bench.json, bench.md and bench.png (ticks/s and × floor against N) to --out.

The parts: (a) :mod:`.benchrtt`; the process probes (CPU, RSS, PSS, start times, imports)
:mod:`.benchprobes`; (b)-(f) :mod:`.benchcosim` (with the lockstep floor of :mod:`.floor`);
the tables and the figure :mod:`.benchreport`. This module is the command.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from .benchcosim import (
    BIG_DURATION,
    BIG_N,
    add_ratios,
    log,
    measure_big,
    measure_cosim,
    measure_inproc,
    measure_lockstep_floor,
    measure_startup,
)
from .benchreport import machine_info, markdown, plot
from .benchrtt import RTT_COUNT, measure_floor

FULL_N = (4, 16, 32, 64)
QUICK_N = (4, 16)
INPROC_N = (4, 64, 1024)

#: The simulated seconds of --quick's start-up run: long enough (several seconds of wall time once
#: every role process is up) that the sampler's memory reading of each role process, taken a second
#: after it appears, falls inside the run; a 1 s run of forked processes could end before it.
QUICK_STARTUP_S = 6.0


def add_bench_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("bench", help="measure the Zenoh floor, co-sim lockstep rates and in-process engines")
    p.add_argument("--quick", action="store_true", help="1 repeat, N = 4 and 16 only, shorter runs (the CI smoke test)")
    p.add_argument("--json", action="store_true", help="print the results as JSON instead of a markdown table")
    p.add_argument("--out", default=None, help="directory for bench.json, bench.md, bench.png (default: runs/bench-<time>)")
    p.add_argument("--repeats", type=int, default=None, help="co-sim repeats per point (default 3; --quick 1)")
    p.add_argument("--n", type=int, action="append", default=None, metavar="N",
                   help="co-sim follower counts (repeatable; default 4 16 32 64, --quick 4 16)")
    p.add_argument("--duration", type=float, default=None, help="co-sim scenario duration in s (default 2.5; --quick 1.5)")
    p.add_argument("--big", action="store_true",
                   help=f"also ring runs of N = {' and '.join(map(str, BIG_N))} ({BIG_DURATION:g} s simulated): start-up, memory, "
                        "rate, missed controls (several minutes, several GB)")
    p.add_argument("--no-plot", action="store_true", help="do not draw bench.png")
    return p


def cmd_bench(args) -> int:
    quick = bool(getattr(args, "quick", False))
    ns = tuple(args.n) if getattr(args, "n", None) else (QUICK_N if quick else FULL_N)
    repeats = args.repeats or (1 if quick else 3)
    duration = args.duration or (1.5 if quick else 2.5)
    big = bool(getattr(args, "big", False))
    out = Path(args.out or f"runs/bench-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    flags = (" --quick" if quick else "") + (" --big" if big else "") + "".join(f" --n {n}" for n in (args.n or ()))
    flags += (f" --repeats {args.repeats}" if args.repeats else "") + (f" --duration {args.duration:g}" if args.duration else "")
    res: dict = {"quick": quick, "repeats": repeats, "cosim_duration_s": duration, "machine": machine_info(),
                 "command": "chatterfree bench" + flags}
    log("round trips ...")
    res["floor"] = measure_floor(RTT_COUNT)
    floor_ns = tuple(sorted(set(ns) | (set(BIG_N) if big else set())))
    log("lockstep floor ...")
    res["lockstep_floor"] = measure_lockstep_floor(floor_ns, quick)
    with tempfile.TemporaryDirectory(prefix="chatterfree-bench-") as tmp:
        res["cosim"] = measure_cosim(ns, repeats, duration, Path(tmp))
        log("start-up ...")
        res["startup"] = measure_startup(1 if quick else repeats, QUICK_STARTUP_S if quick else None, Path(tmp))
        if big:
            res["big"] = measure_big(BIG_N, Path(tmp))
    res["inproc"] = measure_inproc(INPROC_N, quick)
    add_ratios(res)
    res["loadavg_at_end"] = os.getloadavg()
    res["bench_wall_s"] = time.perf_counter() - t0
    (out / "bench.json").write_text(json.dumps(res, indent=2) + "\n")
    md = markdown(res)
    (out / "bench.md").write_text(md)
    if not getattr(args, "no_plot", False):
        plot(res, out / "bench.png")
    if args.json:
        sys.stdout.write(json.dumps(res, indent=2) + "\n")
    else:
        sys.stdout.write(md)
        sys.stdout.write(f"\nwrote {out / 'bench.json'}, {out / 'bench.md'}" + ("" if args.no_plot else f", {out / 'bench.png'}")
                         + f" in {res['bench_wall_s']:.0f} s\n")
    sys.stdout.flush()
    bad = [r for r in res["cosim"] if r["completed"] < r["repeats"]]
    bad += [r for r in res.get("big", []) if not r["completed"] or r["missed_controls"]]
    bad += [r for r in res["lockstep_floor"] if not r.get("ticks_per_s")]
    if not res["startup"]["completed"]:
        bad.append(res["startup"])
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(prog="chatterfree")
    sub = ap.add_subparsers(dest="command", required=True)
    add_bench_parser(sub)
    return cmd_bench(ap.parse_args(["bench", *argv]))


if __name__ == "__main__":
    raise SystemExit(main())
