"""Soak benchmark (not a test): 20 000 ticks of 8 robots with the recorder on.

    python -m chatterfree.orchestrator.analysis.soak [--ticks 20000] [--robots 8] [--out DIR]

Runs ``chatterfree run`` as a subprocess (one OS process per role, real Zenoh), follows its
clock from a separate session, samples the RSS of every process of the run at tick ~1000 and
near the end, and afterwards prints ticks, missed controls, faults, memory growth per process
and the MCAP message counts per wire topic against what a clean run must contain.
"""

from __future__ import annotations

import argparse
import math
import secrets
import tempfile
import time
from pathlib import Path

import psutil

from chatterfree.consensus.scenariobuild import ring_scenario_text
from chatterfree.orchestrator.launch.harness import CosimProcess
from chatterfree.orchestrator.observe import Observer
from chatterfree.transport.session import free_tcp_endpoint


def soak_layout(robots: int) -> list[tuple[tuple[float, float, float], tuple[float, float]]]:
    """Each robot's (pose, offset): slots on a circle of radius 3 m around the leader, which
    starts at (0, -12) heading 0; poses a little off their slots; every number to 6 decimals."""
    out = []
    for i in range(robots):
        a = 2 * math.pi * i / robots
        ox, oy = 3.0 * math.sin(a), 3.0 * math.cos(a)
        px, py = ox + 0.6 * math.cos(3 * a), -12.0 + oy + 0.6 * math.sin(2 * a)
        out.append(((_six(px), _six(py), _six(0.3 * math.sin(5 * a))), (_six(ox), _six(oy))))
    return out


def _six(x: float) -> float:
    return float(f"{x:.6f}")


def soak_scenario(robots: int, ticks: int, dt: float = 0.01) -> str:
    """A ring of ``robots`` unicycles on a circle of radius 3 m around the paper's circle leader."""
    return ring_scenario_text(soak_layout(robots), ticks * dt, dt=dt, name=f"soak-{robots}", seed=3,
                              description=f"Soak: {robots} unicycles in a ring around the circle leader, {ticks} ticks.")


def _processes(run_id: str) -> dict[str, psutil.Process]:
    out = {}
    for p in psutil.process_iter(["pid", "cmdline"]):
        cmd = p.info["cmdline"] or []
        if run_id not in cmd:
            continue
        if "run" in cmd and "--run-id" in cmd:
            name = "orchestrator"
        else:
            role = next((r for r in ("world", "leader", "follower", "record") if r in cmd), "?")
            name = f"follower-{cmd[cmd.index('--id') + 1]}" if role == "follower" else role
        out[name] = p
    return out


def _rss(procs: dict[str, psutil.Process]) -> dict[str, int]:
    out = {}
    for name, p in procs.items():
        try:
            out[name] = p.memory_info().rss
        except psutil.Error:
            pass
    return out


def expected_counts(robots: int, ticks: int) -> dict[str, int]:
    """Wire messages of a clean run, per topic (what the recorder must have logged)."""
    exp = {"clock": ticks, "applied": ticks, "done": 1}
    for i in range(1, robots + 1):
        exp[f"report/follower/{i}"] = 1
    exp["report/world/0"] = exp["report/leader/0"] = exp["report/record/0"] = 1
    exp["event"] = 1  # the topology event of tick 0 (a clean soak has no other)
    return exp


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m chatterfree.orchestrator.analysis.soak", description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--out", default=None)
    ap.add_argument("--sample-at", type=int, default=1000, help="tick of the first RSS sample")
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="chatterfree-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    scenario = out / "soak.toml"
    scenario.write_text(soak_scenario(args.robots, args.ticks))
    run_id = f"soak-{secrets.token_hex(4)}"
    listen = free_tcp_endpoint()
    t0 = time.monotonic()
    proc = CosimProcess(scenario, out / "run", "--quiet", "--no-figures", run_id=run_id, listen=listen)
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    first_k = last_k = None
    try:
        with Observer(listen, run_id, open_timeout=30) as spy:
            first_k = spy.wait_tick(args.sample_at, timeout=120)
            first = _rss(_processes(run_id))
            end_k = max(args.sample_at, args.ticks - max(50, args.ticks // 100))
            while proc.poll() is None:
                try:
                    last_k = spy.wait_tick(end_k, timeout=1.0)
                    break
                except TimeoutError:
                    continue
            if last_k is not None:
                last = _rss(_processes(run_id))
        result = proc.finish(max(600, args.ticks / 10))
    finally:
        proc.kill()
    wall = time.monotonic() - t0
    summary = result.summary
    if summary is None:
        raise RuntimeError(f"{out / 'run'}: no summary.json (exit code {result.exit_code}): {result.last_line()}")
    from mcap.reader import make_reader

    with open(out / "run" / "run.mcap", "rb") as f:
        s = make_reader(f).get_summary()
    stats = None if s is None else s.statistics
    if s is None or stats is None:
        raise RuntimeError(f"{out / 'run' / 'run.mcap'}: no summary statistics (the log was not finished)")
    counts = {s.channels[cid].topic: c for cid, c in stats.channel_message_counts.items()}
    print((result.stdout + result.stderr).strip())
    print(f"\nsoak: {args.robots} robots, exit code {result.exit_code}, wall {wall:.1f} s, "
          f"ticks {summary['ticks']} of {args.ticks}, {summary.get('ticks_per_s') or 0:.0f} ticks/s, "
          f"missed controls {summary['missed_controls']['count']}, faults {len(summary['faults'])}, "
          f"rejected {summary['rejected_messages']}, log_matches_world {summary['log_matches_world']}")
    print(f"RSS (MiB) at tick {first_k} and at tick {last_k}:")
    for name in sorted(first):
        a, b = first[name], last.get(name)
        growth = "" if b is None else f"{(b - a) / a * 100:+.1f} %"
        print(f"  {name:14s} {a / 2**20:7.1f} -> {'-' if b is None else f'{b / 2**20:7.1f}'}  {growth}")
    tot_a, tot_b = sum(first.values()), sum(last.get(n, 0) for n in first)
    if last:
        print(f"  {'total':14s} {tot_a / 2**20:7.1f} -> {tot_b / 2**20:7.1f}  {(tot_b - tot_a) / tot_a * 100:+.1f} %")
    exp = expected_counts(args.robots, args.ticks)
    bad = {t: (counts.get(t, 0), n) for t, n in exp.items() if counts.get(t, 0) != n}
    wire_total = sum(c for t, c in counts.items() if not t.startswith("/"))
    print(f"MCAP: {stats.message_count} messages, {wire_total} wire messages "
          f"(expected {sum(exp.values())}), viewer channels {sum(c for t, c in counts.items() if t.startswith('/'))}; "
          + ("every wire topic as expected" if not bad else f"differing (got, expected): {bad}"))
    extra = sorted(set(counts) - set(exp) - {t for t in counts if t.startswith("/")})
    if extra:
        print(f"  unexpected wire topics: {extra}")
    return 0 if result.exit_code == 0 and not bad else 1


if __name__ == "__main__":
    raise SystemExit(main())
