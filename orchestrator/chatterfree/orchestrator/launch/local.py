"""``chatterfree run --engine cosim``: spawn the run's processes here and watch them.

The processes are those of :func:`.plan.plan` with the world as the run's Zenoh router, on
loopback at a free port unless ``--listen`` says otherwise, started by the launcher
(:class:`.swarm.Swarm`). The orchestrator connects to the world as a client, serves the run
config, and watches the run with a role on the one loop (:class:`.watch.RunWatch`: progress,
the start-up report, the children's exits); it stops everything at the end or on
SIGINT/SIGTERM (the world first), and completes summary.json with each process's pid and
exit code. If the recorder left no summary, the fallback summary says why.

With ``secure=True`` the run gets credentials of its own (``OUT/credentials``, made fresh for
every run): the world's router speaks TLS only, demands a certificate of the run's CA from
every process and enforces the access-control rules; the private keys are deleted when the
run ends, and the CA's key was never written, so nothing of a finished run can be reused.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from chatterfree.consensus.scenario import Scenario
from chatterfree.recorder.runlog import degraded
from chatterfree.runtime import exits
from chatterfree.runtime.exits import RunAborted, UsageError
from chatterfree.runtime.files import write_json
from chatterfree.runtime.process import encode_run_config
from chatterfree.runtime.role import run
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Link
from chatterfree.transport.session import SecureIdentity, TransportError, build_config, free_tcp_endpoint, open_session

from .plan import plan
from .security import check_endpoints, check_listen, write_credentials
from .swarm import Swarm
from .watch import RunWatch, StartupReport, WatchConfig, declare

PROCESS_MB = 60.0  # resident memory of one spawned role process, measured here (54-56 MB each)
#: what one role process forked from the fork server adds (its PSS: 11-12.3 MB at N = 4 and 64,
#: docs/scaling.md; the world is larger), with room to spare
FORKED_PROCESS_MB = 25.0

#: What the orchestrator adds to the recorder's summary.json of a local run (``summarize`` of
#: the log cannot know them): everything else of the live summary equals the log's.
ORCHESTRATOR_KEYS = ("run_id", "endpoint", "processes", "orchestrator_wall_s", "launcher", "security", "summary_missing")


def memory_available_mb() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    return None


def check_capacity(robots: int, *, max_robots: int | None = None, forked: bool = False) -> None:
    """Refuse up front a swarm this machine cannot hold: one process per robot plus the world,
    leader, recorder and orchestrator, about PROCESS_MB each, or FORKED_PROCESS_MB when the
    processes are ``forked`` from the fork server (``max_robots`` overrides)."""
    each = FORKED_PROCESS_MB if forked else PROCESS_MB
    avail = memory_available_mb()
    cap = max_robots if max_robots is not None else (None if avail is None else int(0.9 * avail / each) - 4)
    if cap is not None and robots > cap:
        need = (robots + 4) * each / 1024
        have = "unknown" if avail is None else f"{avail / 1024:.1f} GB"
        raise UsageError(f"{robots} robots need {robots + 4} processes, about {need:.1f} GB of memory ({have} available); "
                         f"this machine takes at most {max(cap, 0)} robots in a co-simulation "
                         "(use --engine inproc, or --max-robots N to override)")


def client_endpoint(listen: str) -> str:
    """Where local children connect to reach a router listening on ``listen``."""
    proto, _, rest = listen.partition("/")
    host, _, port = rest.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::"):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def child_env(sc: Scenario) -> dict[str, str] | None:
    """The children's environment: ours, with a user law's import directory first on PYTHONPATH
    (the entry was found there by this process, so every follower finds the same code)."""
    root = sc.law.user.import_root if sc.law.user is not None else None
    if root is None:
        return None
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    return env


def _connect_to_world(swarm: Swarm, endpoint: str, zenoh_config: str | None, timeout: float,
                      secure: SecureIdentity | None = None, report: StartupReport | None = None) -> Any:
    """The orchestrator's client session to the world's router, retried until ``timeout``."""
    deadline = time.monotonic() + timeout
    world = swarm.get("world")
    while True:
        if report is not None:
            report.tell(time.monotonic())
        try:
            return open_session(mode="client", connect=[endpoint], config_file=zenoh_config, open_timeout=1.0, secure=secure)
        except TransportError as exc:
            if world.poll() is not None:
                said = swarm.last_line("world")
                raise RunAborted(f"the world exited with code {world.returncode} before its router came up on {endpoint}"
                                 + (f": {said}" if said else "")) from None
            if time.monotonic() > deadline:
                said = swarm.last_line("world")
                raise RunAborted(f"the world's router did not come up on {endpoint} within {timeout:g} s (the world process is "
                                 f"still running; {'its last line: ' + said if said else 'it printed nothing'}; "
                                 f"--startup-timeout gives it longer): {exc}") from None


def run_local(sc: Scenario, out: Path, *, run_id: str | None, listen: str | None, deadline: float, startup_timeout: float,
              zenoh_config: str | None, figures: bool, mcap: bool, progress: Callable[[int], None] | None = None,
              settings: dict[str, object] | None = None, viewer: tuple[str, ...] | None = None, secure: bool = False,
              insecure: bool = False, realtime: dict[str, float | int] | None = None, say: Callable[[str], None] | None = None,
              logs: str = "logs", ros2: tuple[str, ...] | None = None, plant: tuple[str, ...] | None = None,
              started_at: float | None = None, fork: bool = True, awaited: tuple[str, ...] = (),
              pace: float | None = None) -> tuple[int, dict[str, Any]]:
    """Run ``sc`` as a co-simulation of local processes; returns (exit code, summary). ``viewer``: the
    flags of a live viewer child (``chatterfree view``), or None for none; ``secure``: fresh
    credentials for this run, mutual TLS and access control; ``realtime``: the world's
    real-time settings (``{"speed": X[, "max_missed": N]}``), or None for lockstep; ``say``: where
    start-up progress goes; ``logs``: the subdirectory of ``out`` for the processes' logs; ``ros2``: the
    flags of a ROS 2 bridge child (``chatterfree ros2``), or None for none; ``plant``: the world's plant
    flags (``--plant ros2 ...``), or None for the built-in integrator; ``started_at``: when the
    command started (:func:`time.monotonic`), from which the start-up lines count (default: now);
    ``fork``: fork the role processes from a fork server (:mod:`.forkserver`) where the platform
    can, rather than spawn each (``--spawn`` says False); ``awaited``: observers started outside
    the run whose token tick 0 waits for (``run --await``); ``pace``: the lockstep's pace in
    simulated seconds per wall-clock second at most (``--speed`` without ``--realtime``), or None."""
    run_id = run_id if run_id is not None else f"{''.join(c if c.isalnum() else '-' for c in sc.name)[:40]}-{secrets.token_hex(4)}"
    try:
        keys.validate_run_id(run_id)
    except ValueError as exc:
        raise UsageError(f"--run: {exc}") from None
    listen = listen or (("tls/" + free_tcp_endpoint().split("/", 1)[1]) if secure else free_tcp_endpoint())
    check_listen("run", [listen], secure=secure, insecure=insecure)
    check_endpoints([listen], secure=secure)
    creds = _fresh_credentials(out / "credentials", run_id, sc) if secure else None
    try:  # a malformed endpoint or config file is bad input (exit 2), not a failed run
        build_config(mode="router", listen=[listen], config_file=zenoh_config,
                     secure=SecureIdentity.from_dir(creds / "world") if creds else None)
    except TransportError as exc:
        if creds is not None:
            _delete_private_keys(creds)
        raise UsageError(str(exc)) from None
    config = encode_run_config(sc, record=True, settings={"deadline": deadline, **(settings or {})})
    interrupted = False

    def on_signal(signum: int, frame: object) -> None:
        nonlocal interrupted
        interrupted = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    t0 = time.perf_counter()
    swarm = None
    link = None
    try:
        endpoint = client_endpoint(listen)
        services = plan(sc.origin, sc.n, run=run_id, connect=endpoint, out=str(out), router="world", listen=listen,
                        startup_timeout=startup_timeout, deadline=deadline, zenoh_config=zenoh_config, figures=figures, mcap=mcap,
                        viewer=viewer, secure=str(creds) if creds else None, insecure=insecure, realtime=realtime, ros2=ros2,
                        plant=plant, awaited=awaited, pace=pace)
        report = StartupReport(services, say, time.monotonic() if started_at is None else started_at)
        swarm = Swarm(out / logs, env=child_env(sc), fork=fork, say=say)
        # the world first: it is the run's router, and every other child's start-up window
        # (--startup-timeout) then begins with the router up, however slowly the world started
        report.spawning(len(services))
        swarm.start([s for s in services if s.role == "world"], each=report.spawned_one)
        report.waiting_for_router(endpoint)
        orchestrator = SecureIdentity.from_dir(creds / "orchestrator") if creds else None
        link = Link(_connect_to_world(swarm, endpoint, zenoh_config, startup_timeout, orchestrator, report), run_id)
        report.spawning(len(services))
        swarm.start([s for s in services if s.role != "world"], each=report.spawned_one)
        report.waiting_for_tokens()
        link.serve(keys.scenario(run_id), lambda: config)
        watch = RunWatch(WatchConfig(run_id), swarm, report, link, wire.NO_CTX, progress=progress)
        declare(link, watch.subscriptions())
        run(watch, link.recv, link.drain, link.take_all, lambda: interrupted)
        swarm.terminate()
    finally:
        if swarm is not None and swarm.alive():
            swarm.terminate()
        for s, h in old.items():
            signal.signal(s, h)
        if link is not None:
            link.close()
        if creds is not None:
            _delete_private_keys(creds)
    wall = time.perf_counter() - t0
    procs = swarm.report()
    summary_path = out / "summary.json"
    summary: dict[str, Any]
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, ValueError):
        rc = next(p["exit_code"] for p in procs if p["role"] == "record")
        summary = {"scenario": sc.name, "engine": "cosim", "completed": False, "end_reason": "no_summary",
                   "summary_missing": f"the recorder exited with code {rc}; its last log line: {swarm.last_line('recorder')!r}"}
    world_rc = next(p["exit_code"] for p in procs if p["role"] == "world")
    if world_rc is not None and world_rc < 0 and not interrupted:
        summary["end_reason"] = "world_lost"  # killed: it was the router, so only we can tell
    summary.update({"run_id": run_id, "endpoint": listen, "processes": procs, "orchestrator_wall_s": wall,
                    "launcher": swarm.launcher})  # ORCHESTRATOR_KEYS
    if creds is not None:
        summary["security"] = {"mode": "mtls+acl", "credentials": str(creds.resolve())}
    try:
        write_json(summary_path, summary)
    except OSError as exc:  # disk full: every process is gone already; the log holds what fitted
        raise RunAborted(f"cannot write {summary_path}: {exc.strerror or exc}; run.mcap holds the run as far as it fitted") from None
    return exit_code(summary, procs, interrupted), summary


def _fresh_credentials(path: Path, run_id: str, sc: Scenario) -> Path:
    """New credentials for this run only (a previous run's in the same directory are replaced)."""
    if path.exists():
        shutil.rmtree(path)
    write_credentials(path, run=run_id, n=sc.n, scenario=sc.name)
    print(f"chatterfree run: secure run {run_id}: fresh credentials in {path} (private keys deleted at the end)", flush=True)
    return path


def _delete_private_keys(creds: Path) -> None:
    """The run is over: its keys must not outlive it (certificates stay as a record of who took part)."""
    for key in creds.glob("*/key.pem"):
        try:
            key.unlink()
        except OSError as exc:
            print(f"chatterfree run: cannot delete {key}: {exc.strerror or exc}", file=sys.stderr)


def exit_code(summary: dict[str, Any], procs: list[dict[str, Any]], interrupted: bool) -> int:
    """The run's exit code: every core process ends with the run's code (or a signal)."""
    if interrupted:
        return exits.INTERRUPTED
    core = [p["exit_code"] for p in procs if p["role"] in ("world", "leader", "record")]
    if any(c not in (exits.OK, exits.DEGRADED) for c in core) or not summary.get("completed"):
        return exits.ABORTED
    return exits.DEGRADED if degraded(summary) else exits.OK

