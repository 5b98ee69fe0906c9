"""The ``chatterfree`` command line: one entry point for users and for every process role."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

from chatterfree.runtime import exits
from chatterfree.runtime.exits import UsageError

from .argtypes import positive_float, positive_int, robot_id


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line and exit code 2."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{self.prog}: error: {one_line(message)}\n")
        raise SystemExit(exits.BAD_INPUT)


def one_line(text: str) -> str:
    """Error messages stay on one line even when they echo user input with newlines."""
    return " ".join(text.replace("\r", "\n").split("\n"))


def _add_transport(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run id (key prefix chatterfree/<run>/)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="open a router listening here (e.g. tcp/0.0.0.0:7447)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (TLS, mTLS, user/password); our keys apply on top")
    p.add_argument("--startup-timeout", type=positive_float("--startup-timeout"), default=30.0,
                   help="seconds to wait for the run config and the other processes (default 30)")
    from .secureflags import add_security_flags

    add_security_flags(p, "DIR/<cn> of this role")


MAX_SPEED = 1000.0  # --realtime --speed: a 10 ms tick every 10 us is already beyond any machine


def _add_realtime(p: argparse.ArgumentParser) -> None:
    p.add_argument("--realtime", action="store_true",
                   help="cosim: tick on the wall clock at dt / speed, waiting for nobody; a missing control is held (docs/network.md)")
    p.add_argument("--speed", type=positive_float("--speed"), default=None,
                   help="simulated seconds per wall-clock second: with --realtime the tick rate (default 1); without it "
                        "a pace the lockstep never runs ahead of, same trajectory (default: as fast as the controls come)")
    p.add_argument("--max-missed", type=positive_int("--max-missed"), default=None, metavar="TICKS",
                   help="with --realtime: a robot from which no control arrives for this many consecutive ticks is dead "
                        "(default: --deadline's worth of ticks)")


def _speed(args: argparse.Namespace) -> float:
    speed = args.speed if args.speed is not None else 1.0
    if speed > MAX_SPEED:
        raise UsageError(f"--speed must be at most {MAX_SPEED:g}, got {speed:g}")
    return float(speed)


def realtime_settings(args: argparse.Namespace) -> dict[str, float | int] | None:
    """{speed, max_missed} of --realtime, or None; UsageError for --max-missed alone."""
    if not args.realtime:
        if args.max_missed is not None:
            raise UsageError("--max-missed needs --realtime")
        return None
    out: dict[str, float | int] = {"speed": _speed(args)}
    if args.max_missed is not None:
        out["max_missed"] = args.max_missed
    return out


def pace_setting(args: argparse.Namespace) -> float | None:
    """--speed without --realtime: the pace of the lockstep (simulated seconds per wall-clock second at most), or None."""
    return None if args.realtime or args.speed is None else _speed(args)


ROLE_COMMANDS = ("world", "leader", "follower", "record", "ros2")


class _VersionAction(argparse.Action):
    """``--version``, which reads the installed version only when asked (importlib.metadata is slow)."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS, default: str = argparse.SUPPRESS,
                 help: str = "show the version and exit") -> None:
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        sys.stdout.write(f"chatterfree {_version()}\n")
        parser.exit()


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with ``only`` one of :data:`ROLE_COMMANDS`, just that role's
    command, so a role process does not import the tools behind the other commands."""
    ap = _Parser(prog="chatterfree", description="Distributed, chatter-free formation control of unicycle robots, co-simulated over Zenoh.")
    ap.add_argument("--version", action=_VersionAction)
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    if only == "ros2":  # a child of `chatterfree run --ros2`: it must subscribe before the run ends
        from .ros2cli import add_ros2_parsers

        add_ros2_parsers(sub, _add_transport, rosbag=False)
        return ap
    if only in ROLE_COMMANDS:
        _add_role_parsers(sub, only)
        return ap

    p = sub.add_parser("run", help="run a scenario (co-simulation by default) and write summary, MCAP log and figures")
    p.add_argument("scenario", nargs="?", default="paper", help="built-in name or TOML file (default: paper)")
    p.add_argument("--engine", default="cosim", choices=("cosim", "inproc", "vectorized"),
                   help="cosim: one OS process per robot over Zenoh; inproc: one loop, agent by agent; "
                        "vectorized: one loop, all agents at once with numpy, same trajectory (default cosim)")
    p.add_argument("--out", default=None, help="output directory (default: runs/<scenario>-<time>)")
    p.add_argument("--deadline", type=positive_float("--deadline"), default=2.0, help="seconds a tick waits for a control (default 2.0)")
    p.add_argument("--startup-timeout", type=positive_float("--startup-timeout"), default=None,
                   help="seconds to wait for every process to be ready (default: 30, more for large swarms)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-record", action="store_true", help="cosim: write no MCAP log (the summary is still written)")
    p.add_argument("--run", "--run-id", dest="run_id", default=None, help="cosim: run id, the key prefix chatterfree/<run>/ (default: random)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="cosim: router endpoint (default tcp/127.0.0.1:<free port>)")
    p.add_argument("--zenoh-config", metavar="FILE", help="cosim: Zenoh JSON5 config passed to every process")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--max-robots", type=int, default=None, metavar="N",
                   help="cosim: the largest swarm to start (default: what the free memory holds, about 25 MB per forked process, 60 MB spawned)")
    p.add_argument("--secure", action="store_true",
                   help="cosim: fresh credentials for this run (in OUT/credentials): mutual TLS and access control")
    p.add_argument("--insecure", action="store_true", help="cosim: allow a --listen beyond loopback without TLS (warns)")
    p.add_argument("--spawn", action="store_true",
                   help="cosim: spawn each process afresh instead of forking it from a fork server that imported the modules once")
    _add_realtime(p)
    from .view.cliargs import add_run_view_flags, add_view_options, add_view_parser

    add_run_view_flags(p)
    from .ros2cli import add_ros2_parsers, add_run_ros2_flags

    add_run_ros2_flags(p)

    sub.add_parser("scenarios", help="list the built-in scenarios")
    p = sub.add_parser("show", help="print a scenario as TOML")
    p.add_argument("scenario", help="built-in name or TOML file")

    p = sub.add_parser("gains", help="spectrum of M, gains and predicted settling times")
    p.add_argument("scenario", nargs="?", default="paper", help="built-in name or TOML file (default: paper)")
    p.add_argument("--settle", type=positive_float("--settle"), default=None, help="target settling time T in s (default: the scenario's)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")

    p = sub.add_parser("summarize", help="recompute summary.json from an MCAP log alone")
    p.add_argument("log", help="a run's run.mcap")
    p.add_argument("--out", default=None, help="write the summary here instead of stdout")

    p = sub.add_parser("replay", help="open a run log in the Rerun viewer")
    p.add_argument("log", help="a run's run.mcap")
    p.add_argument("--save", default=None, metavar="OUT.rrd", help="write an .rrd file instead of opening a viewer")
    add_view_options(p)

    p = sub.add_parser("plot", help="draw formation.png, inputs.png, error.png from an MCAP log")
    p.add_argument("log", help="a run's run.mcap")
    p.add_argument("--out", default=None, help="directory (default: next to the log)")

    from .analysis.bench import add_bench_parser
    from .analysis.compare import add_compare_parser
    from .analysis.delays import add_delays_parser
    from .analysis.sweep import add_sweep_parser
    from .chaos.command import add_chaos_parser
    from .inject import add_inject_parser
    from .launch.compose import add_deploy_parsers
    from .launch.security import add_certs_parser
    from .reproduce import add_reproduce_parser
    from .resume import add_resume_parser

    add_certs_parser(sub)
    add_resume_parser(sub)
    add_reproduce_parser(sub)
    add_chaos_parser(sub)
    add_inject_parser(sub)
    add_compare_parser(sub)
    add_delays_parser(sub)
    add_bench_parser(sub)
    add_sweep_parser(sub)
    add_deploy_parsers(sub)  # serve, compose
    add_view_parser(sub, _add_transport)
    add_ros2_parsers(sub, _add_transport)
    _add_role_parsers(sub, None)
    from .helptext import describe

    describe(sub)
    return ap


def _add_role_parsers(sub: Any, only: str | None) -> None:
    """The commands of the co-simulation's processes (``only``: just that one)."""
    if only in (None, "world"):
        p = sub.add_parser("world", help="run the world (the lockstep tick master) of a co-simulation")
        _add_transport(p)
        p.add_argument("--deadline", type=positive_float("--deadline"), default=2.0, help="seconds a tick waits for a control")
        _add_realtime(p)
        p.add_argument("--await", dest="awaited", action="append", choices=("viewer", "ros2"), default=[],
                       help="an observer started with the run whose token tick 0 waits for (repeatable)")
        from .ros2cli import add_world_plant_flags

        add_world_plant_flags(p)
    if only in (None, "leader"):
        p = sub.add_parser("leader", help="run the leader process of a co-simulation")
        _add_transport(p)
    if only in (None, "follower"):
        p = sub.add_parser("follower", help="run one follower's controller process")
        _add_transport(p)
        p.add_argument("--id", type=robot_id, required=True, help="robot id (1-based)")
    if only in (None, "record"):
        p = sub.add_parser("record", help="run the recorder of a co-simulation (MCAP log and summary)")
        _add_transport(p)
        p.add_argument("--out", required=True, help="directory for run.mcap and summary.json")
        p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
        p.add_argument("--no-mcap", action="store_true", help="collect the summary but write no MCAP log")


def _version() -> str:
    from chatterfree import __version__

    return __version__


def entry() -> None:
    """The ``chatterfree`` program: run :func:`main`, then leave without interpreter teardown.

    Zenoh's native threads may still deliver a callback while Python finalizes; a thread that
    then meets the finalizing interpreter aborts the process ("exception not rethrown"). Every
    file is written and every session closed by the time main returns, so nothing is lost by
    skipping the teardown.
    """
    import os

    try:
        code = main()
    except SystemExit as exc:  # argparse's exits
        code = exc.code if isinstance(exc.code, int) else exits.BAD_INPUT
    except Exception as exc:  # a bug: one line that says so, and the internal-error code
        try:
            sys.stderr.write(f"chatterfree: internal error (please report it): {type(exc).__name__}: {one_line(str(exc))[:500]}\n")
        except OSError:
            pass
        code = exits.INTERNAL
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    ap = build_parser(words[0] if words and words[0] in ROLE_COMMANDS else None)
    args = ap.parse_args(argv)
    from chatterfree.consensus.graph import GraphError
    from chatterfree.consensus.laws import LawError
    from chatterfree.consensus.scenario import ScenarioError

    try:
        return int(_dispatch(args) or 0)
    except (UsageError, ScenarioError, GraphError, LawError) as exc:
        sys.stderr.write(f"chatterfree {args.command}: error: {one_line(str(exc))}\n")
        return exits.BAD_INPUT
    except exits.RunAborted as exc:
        sys.stderr.write(f"chatterfree {args.command}: aborted: {one_line(str(exc))}\n")
        return exits.ABORTED
    except KeyboardInterrupt:
        sys.stderr.write(f"chatterfree {args.command}: interrupted\n")
        return exits.INTERRUPTED
    except BrokenPipeError:
        return exits.OK
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing not in OPTIONAL:
            raise
        sys.stderr.write(f"chatterfree {args.command}: error: this needs {OPTIONAL[missing]}, which is not installed here "
                         f"(the container image leaves it out): pip install {OPTIONAL[missing]}\n")
        return exits.BAD_INPUT


# packages some commands need and an environment may leave out (the container image does)
OPTIONAL = {"rerun": "rerun-sdk", "pyarrow": "pyarrow"}


def _dispatch(args: argparse.Namespace) -> int:
    cmd = args.command
    if cmd == "scenarios":
        return _cmd_scenarios()
    if cmd == "show":
        return _cmd_show(args)
    if cmd == "gains":
        return _cmd_gains(args)
    if cmd == "run":
        return _cmd_run(args)
    if cmd in ("summarize", "replay", "plot"):
        from . import logs

        return int(getattr(logs, f"cmd_{cmd}")(args))
    if cmd == "bench":
        from .analysis.bench import cmd_bench

        return cmd_bench(args)
    if cmd == "compare":
        from .analysis.compare import cmd_compare

        return cmd_compare(args)
    if cmd == "delays":
        from .analysis.delays import cmd_delays

        return cmd_delays(args)
    if cmd == "sweep":
        from .analysis.sweep import cmd_sweep

        return cmd_sweep(args)
    if cmd == "certs":
        from .launch.security import cmd_certs

        return cmd_certs(args)
    if cmd == "resume":
        from .resume import cmd_resume

        return cmd_resume(args)
    if cmd in ("reproduce", "chaos"):
        from .chaos.command import cmd_chaos
        from .reproduce import cmd_reproduce

        return cmd_reproduce(args) if cmd == "reproduce" else cmd_chaos(args)
    if cmd == "inject":
        from .inject import cmd_inject

        return cmd_inject(args)
    if cmd in ("world", "leader", "follower", "record"):
        return _cmd_role(args)
    if cmd == "view":
        from .view.cliargs import cmd_view

        return cmd_view(args)
    if cmd in ("ros2", "rosbag"):
        from . import ros2cli

        return ros2cli.cmd_ros2(args) if cmd == "ros2" else ros2cli.cmd_rosbag(args)
    from .launch.compose import dispatch_deploy

    code = dispatch_deploy(args)
    if code is not None:
        return code
    raise UsageError(f"unknown command {cmd!r}")


def role_config(args: argparse.Namespace) -> Any:
    from chatterfree.runtime.process import Connection, RoleConfig

    from .secureflags import role_identity

    conn = Connection(run=args.run, connect=tuple(args.connect), listen=tuple(args.listen), zenoh_config=args.zenoh_config,
                      secure=role_identity(args.command, args))
    extra: dict[str, object] = {}
    if args.command == "world":
        extra["deadline"] = args.deadline
        extra["awaited"] = tuple(args.awaited)
        extra.update(realtime_settings(args) or {})
        if (pace := pace_setting(args)) is not None:
            extra["pace"] = pace
    if args.command == "record":
        extra.update(out=args.out, figures=not args.no_figures, mcap=not args.no_mcap)
    return RoleConfig(connection=conn, startup_timeout=args.startup_timeout, id=getattr(args, "id", 0), extra=extra)


def _cmd_role(args: argparse.Namespace) -> int:
    cfg = role_config(args)
    if args.command == "world" and args.plant == "ros2":
        from .ros2cli import world_plant_main

        return world_plant_main(args, cfg)
    if args.command == "world" and args.realtime:
        from chatterfree.world.realtime import main as role_main
    elif args.command == "world":
        from chatterfree.world.lockstep import main as role_main
    elif args.command == "leader":
        from chatterfree.agents.leader import main as role_main
    elif args.command == "follower":
        from chatterfree.agents.follower import main as role_main
    else:
        from chatterfree.drawing.outputs import recorder_outputs
        from chatterfree.recorder.recorder import main as record_main

        return record_main(cfg, recorder_outputs())
    return role_main(cfg)


def _cmd_scenarios() -> int:
    from chatterfree.consensus.scenario import builtin_names, load_scenario

    for name in builtin_names():
        sc = load_scenario(name)
        print(f"{name:18s} {sc.n} robots, {sc.duration:g} s at dt = {sc.dt:g} s: {sc.description}")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from chatterfree.consensus.scenario import load_scenario

    sys.stdout.write(load_scenario(args.scenario).source)
    return 0


def _cmd_gains(args: argparse.Namespace) -> int:
    from chatterfree.consensus.gainsreport import format_gains_report, gains_report
    from chatterfree.consensus.scenario import load_scenario

    sc = load_scenario(args.scenario)
    rep = gains_report(sc, args.settle)
    print(json.dumps(rep, indent=2) if args.json else format_gains_report(rep))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from chatterfree.consensus.scenario import load_scenario
    from chatterfree.runtime.files import prepare_out_dir

    from .ros2cli import run_plant_argv, run_ros2_argv
    from .view.cliargs import run_viewer_argv

    sc = load_scenario(args.scenario)
    viewer = run_viewer_argv(args)
    ros2 = run_ros2_argv(args)
    realtime = realtime_settings(args)
    plant = run_plant_argv(args)
    pace = pace_setting(args)
    if (realtime is not None or pace is not None) and args.engine != "cosim":
        flag = "--realtime" if realtime is not None else "--speed"
        raise UsageError(f"{flag} runs the co-simulation; the {args.engine} engine has no wall clock")
    if args.engine == "cosim":
        from .launch.forkserver import available
        from .launch.local import check_capacity

        check_capacity(sc.n, max_robots=args.max_robots, forked=available() and not args.spawn)
    if args.engine == "vectorized":
        from chatterfree.consensus.vectorized import VectorizedUnsupported, check_supported

        try:
            check_supported(sc)
        except VectorizedUnsupported as exc:
            raise UsageError(str(exc)) from None
    out = prepare_out_dir(args.out or f"runs/{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    if args.engine in ("inproc", "vectorized"):
        from .inproc import run_inproc_cli

        return run_inproc_cli(sc, out, figures=not args.no_figures, quiet=args.quiet, engine=args.engine)
    from .launch.local import run_local
    from .launch.plan import startup_timeout_for
    from .progress import TickProgress, command_started

    show = not args.quiet and sys.stdout.isatty()
    observers = tuple(o for o, flags in (("viewer", viewer), ("ros2", ros2)) if flags is not None or o in args.awaited)
    startup = args.startup_timeout if args.startup_timeout is not None else startup_timeout_for(sc.n, observers=observers)
    with TickProgress(sc.ticks, enabled=show) as bar:
        code, summary = run_local(sc, out, run_id=args.run_id, listen=args.listen[0] if args.listen else None, deadline=args.deadline,
                                  startup_timeout=startup, zenoh_config=args.zenoh_config, figures=not args.no_figures,
                                  mcap=not args.no_record, progress=bar.update if show else None, viewer=viewer, ros2=ros2,
                                  secure=args.secure, insecure=args.insecure, realtime=realtime, pace=pace, plant=plant,
                                  started_at=command_started(),
                                  fork=not args.spawn, awaited=tuple(args.awaited),
                                  say=None if args.quiet else (lambda text: print(f"chatterfree run: {text}", file=sys.stderr, flush=True)))
    print_result(out, summary, code, sc.ticks)
    return code


def print_result(out: Path, s: dict[str, Any], code: int, ticks: int) -> None:
    procs = s.get("processes", [])
    bad = [f"{p['role']}-{p['id']} exited {p['exit_code']}" for p in procs if p["exit_code"] not in (0, code)]
    if s.get("final_formation_error") is not None:
        ts = s.get("settling_time")
        tps = s.get("ticks_per_s")
        print(f"{s['scenario']} (cosim, {len(procs)} processes): final formation error {s['final_formation_error']:.3g} m, "
              f"settling time {'never' if ts is None else f'{ts:.2f} s'}, TV/s v {'?' if (tv := s['tv_per_s']['v']) is None else f'{tv:.3g}'}, "
              f"{'?' if tps is None else f'{tps:.0f}'} ticks/s, missed controls {s['missed_controls']['count']}")
    for warning in s.get("warnings") or []:
        print(f"warning: {warning}")
    rt = s.get("realtime")
    if isinstance(rt, dict):
        robots = rt.get("per_robot", [])
        medians = [r["control_age"]["median_ms"] for r in robots if r["control_age"]["median_ms"] is not None]
        p99 = [r["control_age"]["p99_ms"] for r in robots if r["control_age"]["p99_ms"] is not None]
        held = sum(r["applied"]["held"] for r in robots)
        late = sum(r["applied"]["late"] for r in robots)
        print(f"real time at speed {rt['speed']:g} ({rt['period_ms']:.3g} ms per tick): control age median "
              f"{min(medians, default=0):.3g}-{max(medians, default=0):.3g} ms, worst p99 {max(p99, default=0):.3g} ms; "
              f"applied late {late}, held {held}; world overruns {rt['world']['overruns']}")
    if not s.get("completed"):
        print(f"the run stopped at tick {s.get('stopped_at_tick', 0)} of {ticks}: {s.get('end_reason', 'unknown')}"
              + (f" ({s['summary_missing']})" if s.get("summary_missing") else ""))
    if bad:
        print("processes: " + "; ".join(bad))
    files = [f for f in ("run.mcap", "summary.json", "formation.png", "inputs.png", "error.png", "safety.png") if (out / f).exists()]
    print(f"wrote {', '.join(str(out / f) for f in files)} (exit code {code})")
    sys.stdout.flush()
