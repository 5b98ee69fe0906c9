"""``chatterfree chaos SCENARIO [--duration S] [--seed N] [--rate R] [--deadline D] [--speed X] [--out DIR]``.

Writes ``DIR/chaos.json`` (the parameters and the schedule) before the run starts, runs the
co-simulation in ``DIR/run``, paced at ``--speed`` (the lockstep's pace, so that the
schedule's ticks and the faults' wall-clock lengths agree), while :class:`~.execute.ChaosRun` applies the schedule, then
replays the log (``chatterfree reproduce``), checks the invariants (:mod:`.verdict`), prints a
verdict table and writes it, with what each action did, to ``DIR/verdict.json``. Exit 0 only
if every invariant holds, 3 if one does not.
"""

from __future__ import annotations

import argparse
import math
import signal
import time
from pathlib import Path
from typing import Any

from chatterfree.consensus.scenario import load_scenario, with_changes
from chatterfree.recorder.runlog import load_ticks, run_summary
from chatterfree.runtime import exits
from chatterfree.runtime.exits import UsageError
from chatterfree.runtime.files import write_json

from ..reproduce import reproduce
from .execute import ChaosRun, port_free, run_processes
from .schedule import MAX_RATE, make_schedule, schedule_to_json
from .verdict import Evidence, Invariant, check_all

__all__ = ["add_chaos_parser", "cmd_chaos", "MAX_DURATION_S"]

MAX_DURATION_S = 3600.0
MAX_SPEED = 100.0
GONE_WAIT_S = 20.0


def _seed(text: str) -> int:
    if not text.isdigit() or int(text) >= 2**63:
        raise argparse.ArgumentTypeError(f"--seed needs an integer in 0..2**63-1, got {text!r}")
    return int(text)


def add_chaos_parser(sub: Any) -> None:
    from ..argtypes import float_in, positive_float

    p = sub.add_parser("chaos", help="a co-simulation under seeded random faults, then its invariants and a verdict")
    p.add_argument("scenario", help="built-in name or TOML file")
    p.add_argument("--duration", type=float_in("--duration", 0.0, MAX_DURATION_S, above_lo=True), default=None, help="seconds of sim time (default: the scenario's)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the fault schedule (default 0)")
    p.add_argument("--rate", type=float_in("--rate", 0.0, MAX_RATE), default=6.0,
                   help="faults per minute of sim time (default 6; every schedule holds one fault of each kind at least)")
    p.add_argument("--deadline", type=positive_float("--deadline"), default=2.0, help="seconds a tick waits for a control (default 2.0)")
    p.add_argument("--speed", type=float_in("--speed", 0.0, MAX_SPEED, above_lo=True), default=1.0,
                   help="the run's pace, simulated seconds per wall-clock second at most (default 1: a fault's wall-clock "
                        "length is its length in sim time, and the schedule's faults fall where it put them)")
    p.add_argument("--startup-timeout", type=positive_float("--startup-timeout"), default=None,
                   help="seconds to wait for every process (default: as for run)")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory (default runs/chaos-<scenario>-<seed>-<time>)")


def _interrupted(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _leftovers(run_id: str, endpoint: str) -> list[str]:
    """Processes of the run still alive after a bounded wait, and the router's port if still bound."""
    end = time.monotonic() + GONE_WAIT_S
    while (left := run_processes(run_id)) and time.monotonic() < end:
        time.sleep(0.1)
    out = []
    for p in left:
        try:
            out.append(f"process {p.pid} {' '.join(p.cmdline()[2:5])}")
        except Exception:
            continue
    if not port_free(endpoint):
        out.append(f"port {endpoint} still bound")
    return out


def _table(verdict: list[Invariant]) -> str:
    width = max(len(v.name) for v in verdict)
    return "\n".join(f"  {v.name:<{width}}  {'held' if v.held else 'FAILED':<6}  {v.detail}" for v in verdict)


def cmd_chaos(args: argparse.Namespace) -> int:
    sc = load_scenario(args.scenario)
    if args.duration is not None:
        sc = with_changes(sc, {"duration": args.duration})
    out = Path(args.out) if args.out else Path("runs") / f"chaos-{sc.name}-{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "scenario.toml").write_text(sc.source)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot write: {exc.strerror or exc}") from None
    actions = make_schedule(args.seed, robots=sc.n, edges=list(sc.edge_list), ticks=sc.ticks, dt=sc.dt, rate=args.rate,
                            deadline=args.deadline)
    params = {"scenario": sc.name, "duration": sc.duration, "seed": args.seed, "rate": args.rate, "deadline": args.deadline,
              "speed": args.speed}
    write_json(out / "chaos.json", {**params, "schedule": schedule_to_json(actions)})
    stops = sum(a.seconds for a in actions if a.kind in ("stop", "kill"))
    timeout = max(300.0, sc.duration / args.speed + sc.ticks / 20.0 + stops + 60.0 * math.ceil(len(actions) / 4))
    startup = ("--speed", repr(args.speed)) + (() if args.startup_timeout is None else ("--startup-timeout", repr(args.startup_timeout)))
    chaos = ChaosRun(out / "scenario.toml", out, actions, ticks=sc.ticks, deadline=args.deadline, seed=args.seed, timeout=timeout,
                     flags=startup)
    print(f"chatterfree chaos: {sc.name}, {sc.duration:g} s, seed {args.seed}: {len(actions)} faults scheduled "
          f"(written to {out / 'chaos.json'}); run id {chaos.run_id}", flush=True)
    t0 = time.monotonic()
    previous = signal.signal(signal.SIGTERM, _interrupted)  # SIGTERM as Ctrl-C: the run and our followers are stopped
    try:
        result = chaos.run()
    finally:
        signal.signal(signal.SIGTERM, previous)
    leftovers = _leftovers(chaos.run_id, chaos.endpoint)
    run_dir = out / "run"
    log_summary, events = None, []
    replay_code, replay_detail = None, "no log to replay"
    try:
        loaded = load_ticks(run_dir / "run.mcap")
        log_summary = run_summary(loaded.scenario, loaded.trace, loaded.builder, first_tick=loaded.first_tick)
        events = loaded.trace.events
        replay_code, rs = reproduce(run_dir)
        replay_detail = (f"replay {rs['trajectory_sha256'][:16]}... {'=' if rs['matches'] else '!='} run "
                         f"{rs['run_trajectory_sha256'][:16]}... ({len(rs['replayed_outages'])} outages"
                         + ("" if rs["matches"] else f"; first divergent tick {rs['first_divergent_tick']}") + ")")
    except UsageError as exc:
        replay_detail = str(exc)
    ev = Evidence(result.exit_code, result.summary, log_summary, events, replay_code, replay_detail, leftovers, args.deadline)
    verdict = check_all(actions, chaos.done, ev)
    write_json(out / "chaos.json", {**params, "schedule": schedule_to_json(actions),
                                    "executed": [vars(e) for e in chaos.done], "followers_started": chaos.extra_codes()})
    write_json(out / "verdict.json", {**params, "run_exit_code": result.exit_code, "wall_s": round(time.monotonic() - t0, 1),
                                      "invariants": [vars(v) for v in verdict], "held": all(v.held for v in verdict)})
    applied = sum(1 for e in chaos.done if e.status == "applied")
    print(f"{sc.name} under chaos: run exit {result.exit_code}, {applied} of {len(actions)} faults applied")
    print(_table(verdict))
    held = all(v.held for v in verdict)
    print(f"verdict: {'every invariant held' if held else 'an invariant FAILED'}; wrote {out / 'verdict.json'}")
    return exits.OK if held else exits.DEGRADED
