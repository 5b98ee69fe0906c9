"""The plan of a run: one command line per process, the same for every way of launching it.

``chatterfree run`` spawns these commands locally, ``chatterfree compose`` writes them into a
compose file, and the multi-host tests run them under ``ip netns exec``. Each is exactly what
a user would type after ``chatterfree``.

Security: with ``secure=ROOT`` every process gets ``--secure ROOT/<cn>``, the directory of its
own credentials (``chatterfree certs``; ``<cn>`` is ``orchestrator``, ``record``, ``world``,
``leader`` or ``follower-<i>``); with ``insecure=True`` the process that listens gets
``--insecure`` (needed to listen beyond loopback without TLS).

Two topologies:

* ``router="world"`` (a local run): the world opens the run's Zenoh router on ``listen``;
  everyone else, the orchestrator included, connects to it;
* ``router="serve"``: an ``orchestrator`` service (``chatterfree serve``) is the router and the
  scenario server; the world is one more client.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = ["Service", "plan", "DEFAULT_STARTUP_TIMEOUT", "startup_timeout_for"]

DEFAULT_STARTUP_TIMEOUT = 30.0


#: CPU seconds one role process takes to start (interpreter, imports with numpy, session), as
#: ``chatterfree bench`` measures it in its role rows; the start-up of a run is CPU-bound on them
PROCESS_START_CPU_S = 0.35
STARTUP_SAFETY = 3.0
#: What an observer started with the run costs to start, in role processes: the live viewer imports
#: rerun-sdk and pyarrow (2.4 CPU s against a follower's 0.8 s, ``/usr/bin/time python -c 'import
#: chatterfree.drawing.rerun'``), the ROS 2 bridge rosbags' type store (about one follower)
OBSERVER_START_COST = {"viewer": 3, "ros2": 1}


def startup_timeout_for(robots: int, *, cpus: int | None = None, load: float | None = None,
                        observers: tuple[str, ...] = ()) -> float:
    """The default start-up timeout: 30 s, or ``STARTUP_SAFETY`` times what starting the N + 3
    processes of a run and its ``observers`` (see OBSERVER_START_COST) costs on this machine's
    ``cpus`` when they share them with ``load`` other runnable processes (the 1-minute load
    average, counted up to 4 per core)."""
    cpus = cpus or os.cpu_count() or 1
    if load is None:
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = 0.0
    sharing = 1.0 + min(max(load, 0.0), 4.0 * cpus) / cpus
    processes = robots + 3 + sum(OBSERVER_START_COST.get(o, 1) for o in observers)
    return max(DEFAULT_STARTUP_TIMEOUT, 10.0 + STARTUP_SAFETY * PROCESS_START_CPU_S * processes / cpus * sharing)


@dataclass(frozen=True)
class Service:
    name: str  # orchestrator, recorder, world, leader, follower-<i>
    role: str  # serve, record, world, leader, follower
    id: int
    argv: tuple[str, ...]  # after `chatterfree`

    @property
    def cn(self) -> str:
        """The common name of this process's certificate (and its credentials directory)."""
        return {"serve": "orchestrator", "follower": f"follower-{self.id}"}.get(self.role, self.role)


def _fmt(x: float) -> str:
    return f"{x:g}"


def plan(scenario: str, n: int, *, run: str, connect: str, out: str, router: str = "serve", listen: str | None = None,
         startup_timeout: float = DEFAULT_STARTUP_TIMEOUT, deadline: float | None = None, zenoh_config: str | None = None,
         figures: bool = True, mcap: bool = True, serve_extra: tuple[str, ...] = (),
         viewer: tuple[str, ...] | None = None, secure: str | None = None, insecure: bool = False,
         realtime: dict[str, float | int] | None = None, ros2: tuple[str, ...] | None = None,
         plant: tuple[str, ...] | None = None, awaited: tuple[str, ...] = (), pace: float | None = None) -> list[Service]:
    """Every process of a run of ``n`` followers; ``scenario`` is what ``serve`` loads.

    ``viewer``: the flags of a live viewer (``chatterfree view``), or None for no viewer;
    ``secure``: the root of the run's credentials as the processes see it; ``realtime``:
    ``{"speed": X[, "max_missed": N]}`` for a world that ticks on the wall clock, or None;
    ``ros2``: the flags of a ROS 2 bridge (``chatterfree ros2``), or None for none; ``plant``: the
    world's plant flags (``--plant ros2 ...``), or None for the built-in integrator; ``awaited``:
    observers started outside the run (``viewer``, ``ros2``) whose token tick 0 waits for;
    ``pace``: the lockstep world's pace (``--speed`` without ``--realtime``), or None.
    """
    if router not in ("serve", "world"):
        raise ValueError(f"router must be 'serve' or 'world', got {router!r}")
    if router == "world" and listen is None:
        raise ValueError("a world that is the router needs listen")
    if secure is not None and insecure:
        raise ValueError("secure and insecure exclude each other")
    cfg = ("--zenoh-config", zenoh_config) if zenoh_config else ()
    common = ("--run", run, "--connect", connect, "--startup-timeout", _fmt(startup_timeout), *cfg)
    timing: tuple[str, ...] = ("--deadline", _fmt(deadline)) if deadline is not None else ()
    if realtime is not None:
        timing += ("--realtime", "--speed", _fmt(float(realtime["speed"])))
        if realtime.get("max_missed") is not None:
            timing += ("--max-missed", str(int(realtime["max_missed"])))
    if pace is not None:
        if realtime is not None:
            raise ValueError("pace is the lockstep's; a real-time world has its speed")
        timing += ("--speed", _fmt(pace))
    timing += plant or ()
    exposed = ("--insecure",) if insecure else ()
    services: list[Service] = []
    if router == "serve":
        services.append(Service("orchestrator", "serve", 0, ("serve", scenario, "--run", run, "--listen", listen or connect,
                                                               *cfg, *exposed, *serve_extra)))
    record = ["record", *common, "--out", out]
    if not figures:
        record.append("--no-figures")
    if not mcap:
        record.append("--no-mcap")
    services.append(Service("recorder", "record", 0, tuple(record)))
    if router == "world":
        world = ("world", "--run", run, "--listen", listen or "", "--startup-timeout", _fmt(startup_timeout), *cfg, *exposed,
                 *timing)
    else:
        world = ("world", *common, *timing)
    observers = [role for role, flags in (("viewer", viewer), ("ros2", ros2)) if flags is not None]
    observers += [role for role in awaited if role not in observers]  # started outside the run
    world += tuple(arg for role in observers for arg in ("--await", role))
    services.append(Service("world", "world", 0, world))
    services.append(Service("leader", "leader", 0, ("leader", *common)))
    services += [Service(f"follower-{i}", "follower", i, ("follower", *common, "--id", str(i))) for i in range(1, n + 1)]
    if viewer is not None:
        services.append(Service("viewer", "viewer", 0, ("view", *common, *viewer)))
    if ros2 is not None:
        services.append(Service("ros2", "ros2", 0, ("ros2", *common, *ros2)))
    if secure is not None:
        root = secure.rstrip("/")
        services = [Service(s.name, s.role, s.id, (*s.argv, "--secure", f"{root}/{s.cn}")) for s in services]
    return services
