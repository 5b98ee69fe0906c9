"""The ``chatterfree`` command line: one entry point for users and for every process role."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from . import errors
from .errors import UsageError


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line and exit code 2."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        sys.stderr.write(f"{self.prog}: error: {_one_line(message)}\n")
        raise SystemExit(errors.BAD_INPUT)


def _one_line(text: str) -> str:
    """Error messages stay on one line even when they echo user input with newlines."""
    return " ".join(text.replace("\r", "\n").split("\n"))


def _positive_float(name: str):
    def parse(text: str) -> float:
        try:
            val = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(val) or val <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {text!r}")
        return val

    return parse


def _robot_id(text: str) -> int:
    try:
        val = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"robot id must be an integer, got {text!r}") from None
    if val < 1:
        raise argparse.ArgumentTypeError(f"robot id must be >= 1, got {val}")
    return val


def _add_transport(p: argparse.ArgumentParser, *, run_required: bool) -> None:
    p.add_argument("--run", required=run_required, help="run id (key prefix chatterfree/<run>/)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="open a router listening here (e.g. tcp/0.0.0.0:7447)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (TLS, mTLS, user/password); our keys apply on top")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="chatterfree", description="Distributed, chatter-free formation control of unicycle robots, co-simulated over Zenoh.")
    ap.add_argument("--version", action="version", version=f"chatterfree {_version()}")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("run", help="run a scenario (co-simulation by default) and write summary, MCAP log and figures")
    p.add_argument("scenario", nargs="?", default="paper", help="built-in name or TOML file (default: paper)")
    p.add_argument("--engine", default="cosim", help="cosim (one OS process per robot, Zenoh) or inproc (one loop)")
    p.add_argument("--out", default=None, help="output directory (default: runs/<scenario>-<time>)")
    p.add_argument("--deadline", type=_positive_float("--deadline"), default=2.0, help="seconds a tick waits for a control (default 2.0)")
    p.add_argument("--startup-timeout", type=_positive_float("--startup-timeout"), default=30.0, help="seconds to wait for every process to be ready")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-record", action="store_true", help="cosim: do not start the MCAP recorder")
    p.add_argument("--run-id", default=None, help="cosim: run id (default: random)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="cosim: router endpoint (default tcp/127.0.0.1:<free port>)")
    p.add_argument("--zenoh-config", metavar="FILE", help="cosim: Zenoh JSON5 config passed to every process")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    sub.add_parser("scenarios", help="list the built-in scenarios")
    p = sub.add_parser("show", help="print a scenario as TOML")
    p.add_argument("scenario")

    p = sub.add_parser("gains", help="spectrum of M, gains and predicted settling times")
    p.add_argument("scenario", nargs="?", default="paper")
    p.add_argument("--settle", type=_positive_float("--settle"), default=None, help="target settling time T in s (default: the scenario's)")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("summarize", help="recompute summary.json from an MCAP log alone")
    p.add_argument("log")
    p.add_argument("--out", default=None, help="write the summary here instead of stdout")

    p = sub.add_parser("replay", help="open a run log in the Rerun viewer")
    p.add_argument("log")
    p.add_argument("--save", default=None, metavar="OUT.rrd", help="write an .rrd file instead of opening a viewer")

    p = sub.add_parser("plot", help="draw formation.png, inputs.png, error.png from an MCAP log")
    p.add_argument("log")
    p.add_argument("--out", default=None, help="directory (default: next to the log)")

    from .bench import add_bench_parser
    from .compare import add_compare_parser
    from .inject_cmd import add_inject_parser

    add_inject_parser(sub)
    add_compare_parser(sub)
    add_bench_parser(sub)

    for role in ("world", "leader", "record"):
        p = sub.add_parser(role, help=f"run the {role} process of a co-simulation")
        _add_transport(p, run_required=True)
        p.add_argument("--deadline", type=_positive_float("--deadline"), default=2.0)
        p.add_argument("--startup-timeout", type=_positive_float("--startup-timeout"), default=30.0)
        if role == "record":
            p.add_argument("--out", required=True, help="directory for run.mcap and summary.json")
            p.add_argument("--no-figures", action="store_true")
            p.add_argument("--no-mcap", action="store_true", help="collect the summary but write no MCAP log")
    p = sub.add_parser("follower", help="run one follower's controller process")
    _add_transport(p, run_required=True)
    p.add_argument("--id", type=_robot_id, required=True, help="robot id (1-based)")
    p.add_argument("--deadline", type=_positive_float("--deadline"), default=2.0)
    p.add_argument("--startup-timeout", type=_positive_float("--startup-timeout"), default=30.0)
    from .compose import add_deploy_parsers

    add_deploy_parsers(sub)  # serve, compose
    return ap


def _version() -> str:
    from chatterfree import __version__

    return __version__


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    from chatterfree.consensus.graph import GraphError
    from chatterfree.consensus.laws import LawError
    from chatterfree.consensus.scenario import ScenarioError

    try:
        return int(_dispatch(args) or 0)
    except (UsageError, ScenarioError, GraphError, LawError) as exc:
        sys.stderr.write(f"chatterfree {args.command}: error: {_one_line(str(exc))}\n")
        return errors.BAD_INPUT
    except errors.RunAborted as exc:
        sys.stderr.write(f"chatterfree {args.command}: aborted: {_one_line(str(exc))}\n")
        return errors.ABORTED
    except KeyboardInterrupt:
        sys.stderr.write(f"chatterfree {args.command}: interrupted\n")
        return errors.INTERRUPTED
    except BrokenPipeError:
        return errors.OK


def _dispatch(args) -> int:
    cmd = args.command
    if cmd == "scenarios":
        return _cmd_scenarios()
    if cmd == "show":
        return _cmd_show(args)
    if cmd == "gains":
        return _cmd_gains(args)
    if cmd == "run":
        return _cmd_run(args)
    if cmd == "summarize":
        from .logtools import cmd_summarize

        return cmd_summarize(args)
    if cmd == "replay":
        from .logtools import cmd_replay

        return cmd_replay(args)
    if cmd == "plot":
        from .logtools import cmd_plot

        return cmd_plot(args)
    if cmd == "bench":
        from .bench import cmd_bench

        return cmd_bench(args)
    if cmd == "compare":
        from .compare import cmd_compare

        return cmd_compare(args)
    if cmd == "inject":
        from .inject_cmd import cmd_inject

        return cmd_inject(args)
    if cmd in ("world", "leader", "follower", "record"):
        from .roles import run_role

        return run_role(args)
    from .compose import dispatch_deploy

    code = dispatch_deploy(args)
    if code is not None:
        return code
    raise UsageError(f"unknown command {cmd!r}")


def _cmd_scenarios() -> int:
    from chatterfree.consensus.scenario import builtin_names, load_scenario

    for name in builtin_names():
        sc = load_scenario(name)
        print(f"{name:18s} {sc.n} robots, {sc.duration:g} s at dt = {sc.dt:g} s: {sc.description}")
    return 0


def _cmd_show(args) -> int:
    from chatterfree.consensus.scenario import load_scenario

    sys.stdout.write(load_scenario(args.scenario).source)
    return 0


def _cmd_gains(args) -> int:
    from chatterfree.consensus.gainsreport import gains_report, format_gains_report
    from chatterfree.consensus.scenario import load_scenario

    sc = load_scenario(args.scenario)
    rep = gains_report(sc, args.settle)
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(format_gains_report(rep))
    return 0


def _cmd_run(args) -> int:
    from chatterfree.consensus.scenario import load_scenario

    if args.engine not in ("cosim", "inproc"):
        raise UsageError(f"--engine: unknown engine {args.engine!r}; expected cosim or inproc")
    sc = load_scenario(args.scenario)
    from .outputs import prepare_out_dir

    out_name = args.out or f"runs/{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out = prepare_out_dir(out_name)
    if args.engine == "inproc":
        from .inproc import run_inproc_cli

        return run_inproc_cli(sc, out, args)
    from .cosim import run_cosim_cli

    return run_cosim_cli(sc, out, args)
