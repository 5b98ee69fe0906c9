"""``chatterfree inject``: drop links of a running swarm by command.

The command is published on the run's ``inject`` key; the world applies it at the first tick
after it arrives and publishes an ``inject`` event (or ``inject_refused`` with the reason).
Commands: ``drop I-J --for S``, ``isolate I --for S``, ``drop-leader I --for S``.
"""

from __future__ import annotations

import secrets
import time

from chatterfree.transport import keys, wire
from chatterfree.transport.bus import Bus
from chatterfree.transport.session import TransportError, open_session

from .errors import RunAborted, UsageError


def add_inject_parser(sub) -> None:
    p = sub.add_parser("inject", help="drop links of a running swarm (takes effect at the next tick)")
    p.add_argument("--run", required=True, help="run id of the running swarm")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", required=True)
    p.add_argument("--zenoh-config", metavar="FILE")
    p.add_argument("op", choices=("drop", "isolate", "drop-leader"))
    p.add_argument("target", help="I-J for drop, a robot id for isolate / drop-leader")
    p.add_argument("--for", dest="duration", type=float, default=None, help="seconds of sim time (default: to the end)")


def parse_command(op: str, target: str, duration: float | None) -> dict:
    """The wire message for one command, or a UsageError naming what is wrong."""
    if duration is not None and not (duration >= 0 and duration < float("inf")):
        raise UsageError(f"--for must be a duration >= 0, got {duration}")
    cmd_id = secrets.token_hex(4)
    if op == "drop":
        parts = target.split("-")
        if len(parts) != 2 or not all(p.isdigit() and int(p) >= 1 for p in parts) or parts[0] == parts[1]:
            raise UsageError(f"drop needs a link I-J of two different robot ids, got {target!r}")
        return wire.inject_msg(cmd_id, "drop", edge=[int(parts[0]), int(parts[1])], duration=duration)
    if not target.isdigit() or int(target) < 1:
        raise UsageError(f"{op} needs a robot id >= 1, got {target!r}")
    return wire.inject_msg(cmd_id, "isolate" if op == "isolate" else "drop_leader", robot=int(target), duration=duration)


def send(bus: Bus, run: str, msg: dict, timeout: float = 2.0) -> None:
    """Publish once a subscriber (the world) is matched, within ``timeout``."""
    pub = bus.publisher(keys.inject(run))
    end = time.monotonic() + timeout
    while not pub.matching_status.matching:
        if time.monotonic() > end:
            raise RunAborted(f"no world is listening on run {run!r}")
        time.sleep(0.01)
    pub.put(wire.encode(msg))


def cmd_inject(args) -> int:
    msg = parse_command(args.op, args.target, args.duration)
    try:
        keys.validate_run_id(args.run)
        session = open_session(mode="client", connect=args.connect, config_file=args.zenoh_config)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except TransportError as exc:
        raise RunAborted(str(exc)) from None
    with Bus(session, args.run) as bus:
        send(bus, args.run, msg)
        time.sleep(0.1)
    print(f"sent {args.op} {args.target} (command {msg['cmd_id']}) to run {args.run}")
    return 0
