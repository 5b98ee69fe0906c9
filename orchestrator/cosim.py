"""``chatterfree run --engine cosim``: the orchestrator.

It spawns one OS process per role with the same entry points a user or compose would use
(``chatterfree world|leader|follower|record``). The world is the run's Zenoh router, on
loopback at a free port unless --listen says otherwise; the orchestrator connects to it as a
client, serves the scenario to the children, watches them, stops everything at the end or on
SIGINT/SIGTERM (the world first), and completes summary.json with each process's pid and
exit code.
"""

from __future__ import annotations

import ctypes
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

from chatterfree.transport import keys
from chatterfree.transport.bus import Bus
from chatterfree.transport.session import TransportError, build_config, free_tcp_endpoint, open_session

from . import errors
from .errors import RunAborted, UsageError
from .outputs import write_json
from .progress import TickProgress
from .roles import encode_run_config

GRACE_S = 5.0  # how long children get to exit after the world, or after SIGTERM
RECORDER_GRACE_S = 60.0  # the recorder also writes summary and figures


def _die_with_parent() -> None:
    """Child side: get SIGTERM if the orchestrator dies, so no process is left behind."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def client_endpoint(listen: str) -> str:
    """Where local children connect to reach a router listening on ``listen``."""
    proto, _, rest = listen.partition("/")
    host, _, port = rest.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::"):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def role_commands(sc, run_id: str, endpoint: str, out: Path, *, deadline: float, startup: float,
                  zenoh_config: str | None, no_figures: bool, world_listen: str | None = None) -> list[tuple[str, int, list[str]]]:
    """The children of a local run. With ``world_listen`` the world is the Zenoh router (one hop
    less per message than routing through the orchestrator) and everyone else connects to it."""
    base = [sys.executable, "-m", "chatterfree"]
    common = ["--run", run_id, "--connect", endpoint, "--deadline", repr(deadline), "--startup-timeout", repr(startup)]
    if zenoh_config:
        common += ["--zenoh-config", zenoh_config]
    cmds = [("record", 0, base + ["record", *common, "--out", str(out)] + (["--no-figures"] if no_figures else []))]
    if world_listen is None:
        cmds.append(("world", 0, base + ["world", *common]))
    else:
        world_common = [a if a != endpoint else world_listen for a in common]
        world_common[world_common.index("--connect")] = "--listen"
        cmds.append(("world", 0, base + ["world", *world_common]))
    cmds.append(("leader", 0, base + ["leader", *common]))
    for i in range(1, sc.n + 1):
        cmds.append(("follower", i, base + ["follower", *common, "--id", str(i)]))
    return cmds


class Swarm:
    """The child processes of one run."""

    def __init__(self, cmds, log_dir: Path) -> None:
        self.procs: list[tuple[str, int, subprocess.Popen]] = []
        log_dir.mkdir(parents=True, exist_ok=True)
        for role, rid, cmd in cmds:
            log = open(log_dir / f"{role}-{rid}.log", "wb")
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    preexec_fn=_die_with_parent, close_fds=True)
            log.close()
            self.procs.append((role, rid, proc))

    def get(self, role: str) -> subprocess.Popen:
        return next(p for r, _i, p in self.procs if r == role)

    def alive(self) -> list[subprocess.Popen]:
        return [p for _r, _i, p in self.procs if p.poll() is None]

    def terminate(self, grace: float = GRACE_S) -> None:
        """SIGTERM the world first (it ends the run with done = interrupted, which the others
        then see), then everyone; SIGKILL whatever is left after ``grace`` seconds."""
        end = time.monotonic() + grace
        world = self.get("world")
        if world.poll() is None:
            world.send_signal(signal.SIGTERM)
            first = min(end, time.monotonic() + 1.5)
            while world.poll() is None and time.monotonic() < first:
                time.sleep(0.02)
        for p in self.alive():
            p.send_signal(signal.SIGTERM)
        while self.alive() and time.monotonic() < end:
            time.sleep(0.02)
        for p in self.alive():
            p.kill()
        for _r, _i, p in self.procs:
            try:
                p.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                pass

    def report(self) -> list[dict]:
        return [{"role": r, "id": i, "pid": p.pid, "exit_code": p.returncode} for r, i, p in self.procs]


def _connect_to_world(world: subprocess.Popen, endpoint: str, args):
    """The orchestrator's client session to the world's router, retried until start-up times out."""
    deadline = time.monotonic() + args.startup_timeout
    while True:
        try:
            return open_session(mode="client", connect=[endpoint], config_file=args.zenoh_config, open_timeout=1.0)
        except TransportError as exc:
            if world.poll() is not None:
                raise RunAborted(f"the world exited with code {world.returncode} before its router came up on {endpoint}") from None
            if time.monotonic() > deadline:
                raise RunAborted(f"the world's router did not come up on {endpoint}: {exc}") from None


def run_cosim_cli(sc, out: Path, args) -> int:
    run_id = args.run_id if args.run_id is not None else f"{''.join(c if c.isalnum() else '-' for c in sc.name)[:40]}-{secrets.token_hex(4)}"
    try:
        keys.validate_run_id(run_id)
    except ValueError as exc:
        raise UsageError(f"--run-id: {exc}") from None
    listen = args.listen[0] if args.listen else free_tcp_endpoint()
    try:  # a malformed endpoint or config file is bad input (exit 2), not a failed run
        build_config(mode="router", listen=[listen], config_file=args.zenoh_config)
    except TransportError as exc:
        raise UsageError(str(exc)) from None
    config = encode_run_config(sc, record=not args.no_record)
    interrupted = False

    def on_signal(signum, frame) -> None:
        nonlocal interrupted
        interrupted = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    t0 = time.perf_counter()
    swarm = None
    bus = None
    try:
        endpoint = client_endpoint(listen)
        cmds = role_commands(sc, run_id, endpoint, out, deadline=args.deadline, startup=args.startup_timeout,
                             zenoh_config=args.zenoh_config, no_figures=args.no_figures, world_listen=listen)
        if args.no_record:
            cmds[0][2].append("--no-mcap")
        swarm = Swarm(cmds, out / "logs")
        bus = Bus(_connect_to_world(swarm.get("world"), endpoint, args), run_id)
        bus.serve(keys.scenario(run_id), lambda: config)
        show = not args.quiet and sys.stdout.isatty()
        if show:
            bus.subscribe(keys.clock(run_id), "clock")
        world = swarm.get("world")
        recorder = swarm.get("record")
        world_exit_at = None
        with TickProgress(sc.ticks, enabled=show) as bar:
            while True:
                if interrupted:
                    break
                item = bus.get(0.05)
                while item is not None:
                    if item.tag == "clock":
                        bar.update(_tick_of(item.payload))
                    item = bus.get(0.0)
                if world.poll() is not None and world_exit_at is None:
                    world_exit_at = time.monotonic()
                    if world.returncode != 0:
                        break  # the world (the run's router) is gone: nothing else can finish
                if recorder.poll() is not None and world.poll() is None:
                    time.sleep(0.2)  # the world aborts on the recorder's lost token; give it a moment
                if not swarm.alive():
                    break
                if world_exit_at is not None:
                    late = time.monotonic() - world_exit_at
                    others = [p for p in swarm.alive() if p is not recorder]
                    if (others and late > GRACE_S) or late > RECORDER_GRACE_S:
                        break
        swarm.terminate()
    finally:
        if swarm is not None and swarm.alive():
            swarm.terminate()
        for s, h in old.items():
            signal.signal(s, h)
        if bus is not None:
            bus.close()
    wall = time.perf_counter() - t0
    procs = swarm.report()
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {"scenario": sc.name, "engine": "cosim", "completed": False}
    world_rc = next(p["exit_code"] for p in procs if p["role"] == "world")
    if world_rc not in (0, None) and world_rc < 0 and not interrupted:
        summary["end_reason"] = "world_lost"  # killed: it was the router, so only we can tell
    summary["run_id"] = run_id
    summary["endpoint"] = listen
    summary["processes"] = procs
    summary["orchestrator_wall_s"] = wall
    write_json(summary_path, summary)
    code = _exit_code(summary, procs, interrupted)
    _print_result(out, summary, procs, code)
    return code


def _tick_of(payload: bytes) -> int:
    try:
        import msgpack

        return int(msgpack.unpackb(payload).get("k", 0)) + 1
    except Exception:
        return 0


def _exit_code(summary: dict, procs: list[dict], interrupted: bool) -> int:
    if interrupted:
        return errors.INTERRUPTED
    core = {p["role"]: p["exit_code"] for p in procs if p["role"] in ("world", "leader", "record")}
    if any(c != 0 for c in core.values()) or not summary.get("completed"):
        return errors.ABORTED
    if summary.get("faults") or summary.get("missed_controls", {}).get("count"):
        return errors.DEGRADED
    return errors.OK


def _print_result(out: Path, s: dict, procs: list[dict], code: int) -> None:
    bad = [f"{p['role']}-{p['id']} exited {p['exit_code']}" for p in procs if p["exit_code"] != 0]
    if "final_formation_error" in s:
        ts = s.get("settling_time")
        tps = s.get("ticks_per_s")
        print(
            f"{s['scenario']} (cosim, {len(procs)} processes): final formation error {s['final_formation_error']:.3g} m, "
            f"settling time {'never' if ts is None else f'{ts:.2f} s'}, TV/s v {s['tv_per_s']['v']:.3g}, "
            f"{'?' if tps is None else f'{tps:.0f}'} ticks/s, missed controls {s['missed_controls']['count']}"
        )
    if bad:
        print("processes: " + "; ".join(bad))
    files = [f for f in ("run.mcap", "summary.json", "formation.png", "inputs.png", "error.png", "safety.png") if (out / f).exists()]
    print(f"wrote {', '.join(str(out / f) for f in files)} (exit code {code})")
    sys.stdout.flush()
