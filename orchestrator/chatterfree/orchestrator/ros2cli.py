"""Command-line flags of the ROS 2 commands: ``chatterfree ros2``, ``chatterfree rosbag``, and
``--ros2`` of ``chatterfree run``. Every ROS 2 command first checks that the ``[ros2]`` extra is
installed (one line naming ``pip install 'chatterfree[ros2]'``, exit 2)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from chatterfree.runtime.exits import UsageError

__all__ = ["add_ros2_parsers", "add_run_ros2_flags", "run_ros2_argv", "run_plant_argv", "add_world_plant_flags", "world_plant_main",
           "cmd_ros2", "cmd_rosbag", "domain"]

DISTROS = ("jazzy", "kilted", "rolling", "humble")
FORMATS = ("rmw_zenoh", "ros2dds")
SECURE_DDS = ("--format ros2dds cannot run with --secure: the DDS bridge's keys are bare topic names, which the access "
              "rules cannot tell from other keys (use the rmw_zenoh format)")
PLANTS = ("integrator", "ros2")
CMD_VEL_WARNING = ("warning: --publish-cmd-vel puts the simulation's commands on /<namespace>/cmd_vel: any robot listening "
                   "there on ROS 2 domain {domain} will move")


def domain(text: str) -> int:
    try:
        val = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--domain must be an integer in 0..232, got {text!r}") from None
    if not 0 <= val <= 232:
        raise argparse.ArgumentTypeError(f"--domain must be in 0..232 (ROS_DOMAIN_ID), got {val}")
    return val


def _require() -> None:
    from chatterfree.transport.ros2.typesupport import Ros2Unavailable, require

    try:
        require()
    except Ros2Unavailable as exc:
        raise UsageError(str(exc)) from None


def _namespace(template: str) -> str:
    from chatterfree.transport.ros2.rmw import check_namespace_template

    try:
        return check_namespace_template(template)
    except ValueError as exc:
        raise UsageError(f"--namespace: {exc}") from None


def _add_graph_flags(p: argparse.ArgumentParser, *, prefix: str = "") -> None:
    p.add_argument("--domain", type=domain, default=0, help=f"{prefix}ROS_DOMAIN_ID of the ROS 2 graph, 0..232 (default 0)")
    p.add_argument("--namespace", default="robot{i}", metavar="TEMPLATE",
                   help=f"{prefix}namespace of robot i, with {{i}} for its id (default robot{{i}}: /robot1/odom, ...)")
    p.add_argument("--distro", default="jazzy", choices=DISTROS,
                   help=f"{prefix}ROS 2 distro whose type hashes the keys carry (humble: TypeHashNotSupported; default jazzy)")


def add_ros2_parsers(sub: Any, transport: Any, *, rosbag: bool = True) -> None:
    """``chatterfree ros2`` (the bridge role) and ``chatterfree rosbag`` (the export)."""
    p = sub.add_parser("ros2", help="mirror a running swarm on a ROS 2 graph (rmw_zenoh keys and tokens; read-only)")
    transport(p)
    _add_graph_flags(p)
    p.add_argument("--format", default="rmw_zenoh", choices=FORMATS,
                   help="rmw_zenoh (keys, tokens, attachments of ROS 2's Zenoh middleware) or ros2dds (keys of "
                        "zenoh-plugin-ros2dds, for robots that still run DDS); default rmw_zenoh")
    p.add_argument("--publish-cmd-vel", action="store_true",
                   help="also publish each robot's applied command on /<namespace>/cmd_vel (warns: it moves any robot listening there)")
    if not rosbag:
        return
    p = sub.add_parser("rosbag", help="write a rosbag2 bag (MCAP storage) of a run log: odom, cmd_vel, tf, clock of every tick")
    p.add_argument("log", help="a run's run.mcap")
    p.add_argument("--out", required=True, metavar="DIR", help="the bag directory to create (must not exist)")
    _add_graph_flags(p)


def add_run_ros2_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ros2", action="store_true", help="cosim: mirror the run on a ROS 2 graph (`chatterfree ros2` beside the swarm)")
    p.add_argument("--await", dest="awaited", action="append", choices=("viewer", "ros2"), default=[],
                   help="cosim: tick 0 waits (up to --startup-timeout) for a `chatterfree view` or `chatterfree ros2` started "
                        "on its own, so that it sees every tick (repeatable)")
    p.add_argument("--plant", default=None, choices=PLANTS,
                   help="with --realtime: ros2 drives ROS 2 robots (Twist on cmd_vel, poses from odom) instead of integrating "
                        "them (default integrator; docs/ros2.md)")
    p.add_argument("--domain", type=domain, default=None, help="with --ros2 or --plant ros2: ROS_DOMAIN_ID, 0..232 (default 0)")
    p.add_argument("--namespace", default=None, metavar="TEMPLATE",
                   help="with --ros2 or --plant ros2: namespace of robot i (default robot{i})")
    p.add_argument("--distro", default=None, choices=DISTROS,
                   help="with --ros2 or --plant ros2: the distro of the type hashes (default jazzy)")
    p.add_argument("--ros2-format", default=None, choices=FORMATS, help="with --ros2: rmw_zenoh (default) or ros2dds")
    p.add_argument("--publish-cmd-vel", action="store_true", help="with --ros2: also publish the applied commands on cmd_vel (warns)")


def run_ros2_argv(args: argparse.Namespace) -> tuple[str, ...] | None:
    """The flags of the ``ros2`` child of ``chatterfree run`` (after ``ros2 --run ID --connect EP``), or None."""
    given = {"--domain": args.domain, "--namespace": args.namespace, "--distro": args.distro, "--ros2-format": args.ros2_format}
    if not args.ros2:
        for flag, value in [*given.items(), ("--publish-cmd-vel", args.publish_cmd_vel or None)]:
            if value is not None and not (args.plant == "ros2" and flag in _GRAPH_FLAGS):
                raise UsageError(f"{flag} needs --ros2" + (" or --plant ros2" if flag in _GRAPH_FLAGS else ""))
        return None
    if args.engine != "cosim":
        raise UsageError("--ros2 needs the cosim engine (the bridge reads the swarm over Zenoh)")
    _require()
    argv = _graph_argv(args)
    if args.ros2_format is not None:
        if args.ros2_format == "ros2dds" and args.secure:
            raise UsageError(SECURE_DDS)
        argv += ["--format", args.ros2_format]
    if args.publish_cmd_vel:
        print("chatterfree run: " + CMD_VEL_WARNING.format(domain=args.domain or 0), file=sys.stderr, flush=True)
        argv.append("--publish-cmd-vel")
    return tuple(argv)


_GRAPH_FLAGS = ("--domain", "--namespace", "--distro")


def _graph_argv(args: argparse.Namespace) -> list[str]:
    """The ROS 2 graph flags of ``run`` that were given (domain, namespace, distro), checked."""
    argv: list[str] = []
    if args.domain is not None:
        argv += ["--domain", str(args.domain)]
    if args.namespace is not None:
        argv += ["--namespace", _namespace(args.namespace)]
    if args.distro is not None:
        argv += ["--distro", args.distro]
    return argv


def run_plant_argv(args: argparse.Namespace) -> tuple[str, ...] | None:
    """The world's plant flags of ``chatterfree run --plant ros2`` (its graph: domain, namespace,
    distro), or None for the built-in integrator; UsageError for a ROS 2 plant without --realtime."""
    if args.plant in (None, "integrator"):
        return None
    if not args.realtime:
        raise UsageError("--plant ros2 needs --realtime (the robots move on their own clock, not in lockstep)")
    _require()
    return ("--plant", "ros2", *_graph_argv(args))


def add_world_plant_flags(p: argparse.ArgumentParser) -> None:
    """``chatterfree world``'s plant: the built-in integrator, or ROS 2 robots on a graph."""
    p.add_argument("--plant", default="integrator", choices=PLANTS,
                   help="with --realtime: ros2 drives ROS 2 robots instead of integrating them (default integrator)")
    _add_graph_flags(p, prefix="with --plant ros2: ")


def world_plant_main(args: argparse.Namespace, cfg: Any) -> int:
    """``chatterfree world --realtime --plant ros2``: the real-time world driving the robots of a ROS 2 graph."""
    _require()
    if not args.realtime:
        raise UsageError("--plant ros2 needs --realtime (the robots move on their own clock, not in lockstep)")
    from chatterfree.ros2.plant import PlantConfig, Ros2Plant
    from chatterfree.runtime.process import run_process
    from chatterfree.world import realtime

    pcfg = PlantConfig(domain=args.domain, namespace=_namespace(args.namespace), distro=args.distro, deadline=args.deadline)

    def build(rc: Any, setup: Any, out: Any, link: Any) -> Any:
        return realtime.build(rc, setup, out, link, plant=Ros2Plant.on_link(pcfg, setup.scenario, link))

    return run_process(cfg, build)


def cmd_ros2(args: argparse.Namespace) -> int:
    _require()
    from chatterfree.runtime.process import Connection, RoleConfig

    from .launch.security import role_identity

    namespace = _namespace(args.namespace)
    if args.format == "ros2dds" and args.secure is not None:
        raise UsageError(SECURE_DDS)
    if args.publish_cmd_vel:
        print("chatterfree ros2: " + CMD_VEL_WARNING.format(domain=args.domain), file=sys.stderr, flush=True)
    conn = Connection(run=args.run, connect=tuple(args.connect), listen=tuple(args.listen), zenoh_config=args.zenoh_config,
                      secure=role_identity("ros2", args))
    cfg = RoleConfig(connection=conn, startup_timeout=args.startup_timeout,
                     extra={"domain": args.domain, "namespace": namespace, "format": args.format, "distro": args.distro,
                            "cmd_vel": args.publish_cmd_vel})
    from chatterfree.ros2.bridge import main

    return main(cfg)


def cmd_rosbag(args: argparse.Namespace) -> int:
    _require()
    from .rosbag import export

    print(export(args.log, args.out, namespace=_namespace(args.namespace), distro=args.distro).line(), flush=True)
    return 0
