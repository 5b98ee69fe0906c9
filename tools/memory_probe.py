"""Where a role process's memory goes: PSS, USS, threads and a smaps breakdown of the followers
of ``chatterfree run``, for environment variants measured side by side (docs/scaling.md,
"Memory per process").

Usage: python tools/memory_probe.py [--n 4] [--n 64] [--repeats 2] [--variant NAME[:VAR=VALUE]] ... [--python NAME=PYTHON] [--out DIR]

N = 4 runs the built-in ``paper``; another N runs the bench's ring of N robots for
``--ring-duration`` simulated seconds. Every run has ``--no-figures --no-record``. The
orchestrator of a variant gets the variables given (and passes them, as every variable, to the
fork server and its children); ``--python`` runs another checkout's interpreter (a baseline of
other code). Runs are interleaved (variant after variant, repeat after repeat) so that the load
of the machine falls on all alike.

The followers' peak PSS and USS come from the bench's sampler
(:class:`~chatterfree.orchestrator.analysis.benchprobes.CpuSampler`: /proc/PID/smaps_rollup
every 2 s); threads are the largest count of /proc/PID/task; the breakdown is of follower 2's
/proc/PID/smaps at its largest PSS, by mapping (kB: PSS, private dirty). Nothing here is
asserted: these are figures to read next to each other.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
from pathlib import Path

from chatterfree.orchestrator.analysis.benchcosim import ring_scenario_toml
from chatterfree.orchestrator.analysis.benchprobes import CpuSampler
from chatterfree.orchestrator.launch.harness import CosimProcess


def smaps_breakdown(pid: int) -> dict[str, tuple[int, int]] | None:
    """kB of (PSS, private dirty) of ``pid`` by kind of mapping: the heap, anonymous mappings,
    thread stacks, libpython, numpy, zenoh, other files; None when it is gone."""
    out: dict[str, list[int]] = {}
    kind = "other"
    try:
        with open(f"/proc/{pid}/smaps") as f:
            for line in f:
                head = line.split(None, 5)
                if "-" in head[0] and len(head) >= 5 and not head[0].endswith(":"):
                    path = head[5].strip() if len(head) > 5 else ""
                    kind = ("heap" if path == "[heap]" else "stack" if path.startswith("[stack") else
                            "anon" if path == "" or path.startswith("[anon") else
                            "libpython" if "libpython" in path or path.endswith("/python3.11") else
                            "numpy" if "numpy" in path else "zenoh" if "zenoh" in path else
                            "vdso/vvar" if path.startswith("[v") else "other files")
                    out.setdefault(kind, [0, 0])
                elif head[0] == "Pss:":
                    out[kind][0] += int(head[1])
                elif head[0] == "Private_Dirty:":
                    out[kind][1] += int(head[1])
    except (OSError, ValueError, IndexError):
        return None
    return {k: (v[0], v[1]) for k, v in out.items()}


def anon_regions(pid: int) -> list[tuple[int, int, int]]:
    """(size kB, PSS kB, private dirty kB) of each anonymous mapping of ``pid`` with any private dirty page."""
    rows: list[tuple[int, int, int]] = []
    cur: list[int] | None = None
    try:
        with open(f"/proc/{pid}/smaps") as f:
            for line in f:
                head = line.split(None, 5)
                if "-" in head[0] and len(head) >= 5 and not head[0].endswith(":"):
                    if cur is not None and cur[2]:
                        rows.append((cur[0], cur[1], cur[2]))
                    path = head[5].strip() if len(head) > 5 else ""
                    cur = [0, 0, 0] if path == "" else None
                elif cur is not None and head[0] in ("Size:", "Pss:", "Private_Dirty:"):
                    cur[("Size:", "Pss:", "Private_Dirty:").index(head[0])] = int(head[1])
    except (OSError, ValueError, IndexError):
        return []
    if cur is not None and cur[2]:
        rows.append((cur[0], cur[1], cur[2]))
    return rows


class DetailSampler(threading.Thread):
    """Every second: each follower's thread count; follower 2's smaps breakdown at its largest PSS."""

    def __init__(self, sampler: CpuSampler) -> None:
        super().__init__(daemon=True)
        self.sampler = sampler
        self.threads: dict[int, int] = {}
        self.best: tuple[int, dict, list] | None = None
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.wait(1.0):
            for pid, role in list(self.sampler.roles.items()):
                if not role.startswith("follower"):
                    continue
                try:
                    self.threads[pid] = max(self.threads.get(pid, 0), len(os.listdir(f"/proc/{pid}/task")))
                except OSError:
                    continue
                if role == "follower-2":
                    parts = smaps_breakdown(pid)
                    if parts is not None:
                        pss = sum(v[0] for v in parts.values())
                        if self.best is None or pss > self.best[0]:
                            self.best = (pss, parts, anon_regions(pid))


def one_run(n: int, scenario: str, env: dict[str, str], python: str, workdir: Path, tag: str) -> dict:
    out = workdir / tag
    saved = dict(os.environ)
    os.environ.update(env)
    try:
        proc = CosimProcess(scenario, out, "--quiet", "--no-figures", "--no-record", python=python)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    load = os.getloadavg()[0]
    sampler = CpuSampler(proc.pid, period=0.1)
    detail = DetailSampler(sampler)
    sampler.start()
    detail.start()
    try:
        result = proc.finish(600.0)
    finally:
        sampler.halt.set()
        detail.halt.set()
        sampler.join()
        detail.join()
        proc.kill()
    mems = [m for pid, m in sampler.memory.items() if sampler.roles.get(pid, "").startswith("follower")]
    summary = result.summary or {}
    world = [m for pid, m in sampler.memory.items() if sampler.roles.get(pid) == "world"]
    return {"n": n, "tag": tag, "exit_code": result.exit_code, "load_before": load, "load_after": os.getloadavg()[0],
            "ticks_per_s": summary.get("ticks_per_s"), "sha256": (summary.get("trajectory_sha256") or "")[:16],
            "followers": len(mems),
            "pss_mb": statistics.median(m[0] for m in mems) / 2**20 if mems else None,
            "uss_mb": statistics.median(m[1] for m in mems) / 2**20 if mems else None,
            "pss_mb_max": max(m[0] for m in mems) / 2**20 if mems else None,
            "world_pss_mb": world[0][0] / 2**20 if world else None,
            "threads": statistics.median(detail.threads.values()) if detail.threads else None,
            "follower2": None if detail.best is None else {
                "pss_kb": detail.best[0], "by_kind_kb": detail.best[1],
                "anon_regions_kb": sorted(detail.best[2], key=lambda r: -r[2])[:12]}}


def parse_variants(texts: list[str]) -> dict[str, dict[str, str]]:
    """``NAME`` or ``NAME:VAR=VALUE`` each; the variables of one NAME given several times add up."""
    variants: dict[str, dict[str, str]] = {}
    for text in texts:
        name, colon, item = text.partition(":")
        env = variants.setdefault(name, {})
        if colon:
            key, eq, value = item.partition("=")
            if not eq or not key:
                raise SystemExit(f"memory_probe: a variant's variable needs VAR=VALUE: {item!r}")
            env[key] = value
    return variants


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, action="append", help="follower counts (default 4 and 64)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--ring-duration", type=float, default=5.0)
    ap.add_argument("--variant", action="append",
                    help="NAME or NAME:VAR=VALUE, repeatable (one NAME's variables add up; default: one, 'base', as it is)")
    ap.add_argument("--python", action="append", default=[], help="NAME=PATH: that variant runs this interpreter")
    ap.add_argument("--out", type=Path, help="directory for the runs and memory.json (default: a temp dir, removed)")
    args = ap.parse_args()
    variants = parse_variants(args.variant or ["base"])
    pythons = dict(p.split("=", 1) for p in args.python)
    rows = []
    with tempfile.TemporaryDirectory(prefix="chatterfree-memory-") as tmp:
        work = args.out or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for n in args.n or [4, 64]:
            scenario = "paper"
            if n != 4:
                scenario = str(work / f"ring-{n}.toml")
                Path(scenario).write_text(ring_scenario_toml(n, args.ring_duration))
            for rep in range(args.repeats):
                for name, env in variants.items():
                    row = one_run(n, scenario, env, pythons.get(name, sys.executable), work, f"{name}-n{n}-r{rep}")
                    row["variant"] = name
                    rows.append(row)
                    f2 = row["follower2"] or {}
                    kinds = " ".join(f"{k} {v[0]}/{v[1]}" for k, v in sorted((f2.get("by_kind_kb") or {}).items(),
                                                                           key=lambda kv: -kv[1][1]))
                    print(f"N={n} {name:12s} rep {rep}: follower PSS {fmt(row['pss_mb'])} MB (max {fmt(row['pss_mb_max'])}) "
                          f"USS {fmt(row['uss_mb'])} MB, threads {row['threads']}, world PSS {fmt(row['world_pss_mb'])} MB, "
                          f"{fmt(row['ticks_per_s'], '.0f')} ticks/s, load {row['load_before']:.1f}->{row['load_after']:.1f}, "
                          f"exit {row['exit_code']}, sha {row['sha256']}", flush=True)
                    print(f"    follower 2 smaps (kB PSS/private dirty): total {f2.get('pss_kb')}: {kinds}", flush=True)
                    print(f"    its anonymous mappings by private dirty (size, PSS, dirty kB): {f2.get('anon_regions_kb')}",
                          flush=True)
        if args.out:
            (work / "memory.json").write_text(json.dumps(rows, indent=1))
    return 0


def fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


if __name__ == "__main__":
    raise SystemExit(main())
