"""Command-line flags of the views: ``chatterfree view``, and ``--view/--foxglove`` of ``chatterfree run``."""

from __future__ import annotations

import argparse
from typing import Any

from chatterfree.runtime.exits import UsageError

__all__ = ["port", "add_view_options", "add_run_view_flags", "run_viewer_argv", "cmd_view", "replay_options"]

DEFAULT_FOXGLOVE_PORT = 8765
MAX_URL = 2048


def port(text: str) -> int:
    try:
        val = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port must be an integer, got {text!r}") from None
    if not 0 <= val <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535 (0: any free port), got {val}")
    return val


def _url(text: str) -> str:
    if len(text) > MAX_URL or not text.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise argparse.ArgumentTypeError(f"--view-url must be a Rerun gRPC URL such as rerun+http://127.0.0.1:9876/proxy, got {text[:80]!r}")
    return text


def _seconds(text: str) -> float:
    try:
        val = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0.0 < val <= 3600.0:
        raise argparse.ArgumentTypeError(f"expected seconds in (0, 3600], got {text!r}")
    return val


def _fps(text: str) -> float:
    try:
        val = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--max-fps must be a number, got {text!r}") from None
    if not 0.0 < val <= 240.0:
        raise argparse.ArgumentTypeError(f"--max-fps must be in (0, 240], got {text!r}")
    return val


def add_view_options(p: argparse.ArgumentParser) -> None:
    """How the scene is drawn (replay and live alike)."""
    p.add_argument("--trail", type=_seconds, default=10.0, metavar="SECONDS", help="seconds of trail behind each robot (default 10)")
    p.add_argument("--camera", choices=("follow", "fit"), default="follow",
                   help="follow the formation (default), or fit the whole run in a still view")


def add_view_parser(sub: Any, transport: Any) -> None:
    """``chatterfree view``: the live view of a run, from anywhere that reaches its router."""
    p = sub.add_parser("view", help="show a running swarm live in Rerun and/or Foxglove (a read-only Zenoh client)")
    transport(p)
    p.add_argument("--foxglove", nargs="?", type=port, const=DEFAULT_FOXGLOVE_PORT, default=None, metavar="PORT",
                   help=f"serve the run to Foxglove on ws://HOST:PORT (default port {DEFAULT_FOXGLOVE_PORT})")
    p.add_argument("--foxglove-host", default="127.0.0.1", help="address the Foxglove server binds (default 127.0.0.1)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--view-url", type=_url, default=None, metavar="URL", help="stream to the Rerun viewer at this gRPC URL")
    out.add_argument("--save", default=None, metavar="OUT.rrd", help="write the Rerun stream to a file instead of a viewer")
    out.add_argument("--no-rerun", action="store_true", help="no Rerun output (Foxglove only)")
    p.add_argument("--max-fps", type=_fps, default=20.0, metavar="FPS", help="frames drawn per second at most (default 20)")
    add_view_options(p)


def add_run_view_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--view", action="store_true", help="cosim: show the run live in Rerun (spawns the viewer unless --view-url)")
    p.add_argument("--view-url", type=_url, default=None, metavar="URL",
                   help="cosim: stream the live view to the Rerun viewer at this gRPC URL (implies --view)")
    p.add_argument("--foxglove", nargs="?", type=port, const=DEFAULT_FOXGLOVE_PORT, default=None, metavar="PORT",
                   help=f"cosim: serve the run live to Foxglove on ws://127.0.0.1:PORT (default {DEFAULT_FOXGLOVE_PORT})")


def run_viewer_argv(args: argparse.Namespace) -> tuple[str, ...] | None:
    """The flags of the viewer child of ``chatterfree run`` (after ``view --run ID --connect EP``), or None."""
    rerun = bool(args.view or args.view_url)
    if not rerun and args.foxglove is None:
        return None
    if args.engine != "cosim":
        raise UsageError("--view, --view-url and --foxglove need the cosim engine (the live view reads the swarm over Zenoh)")
    argv: list[str] = []
    if args.view_url:
        argv += ["--view-url", args.view_url]
    elif rerun:
        from chatterfree.drawing.rerun import spawnable_viewer

        spawnable_viewer()  # refuse now, before a swarm starts
    else:
        argv.append("--no-rerun")
    if args.foxglove is not None:
        argv += ["--foxglove", str(args.foxglove)]
    return tuple(argv)


def cmd_view(args: argparse.Namespace) -> int:
    from chatterfree.runtime.process import Connection

    from .live import LiveConfig, main

    conn = Connection(run=args.run, connect=tuple(args.connect), listen=tuple(args.listen), zenoh_config=args.zenoh_config,
                      secure=getattr(args, "secure", None))
    cfg = LiveConfig(connection=conn, startup_timeout=args.startup_timeout, rerun=not args.no_rerun, save=args.save, url=args.view_url,
                     foxglove_port=args.foxglove, foxglove_host=args.foxglove_host, max_fps=args.max_fps, trail_s=args.trail,
                     camera=args.camera)
    if not cfg.rerun and cfg.foxglove_port is None:
        raise UsageError("nothing to show: --no-rerun without --foxglove")
    return main(cfg)


def replay_options(args: argparse.Namespace) -> Any:
    from chatterfree.drawing.rerun import ViewOptions

    return ViewOptions(trail_s=getattr(args, "trail", 10.0), camera=getattr(args, "camera", "follow"))
