"""``chatterfree bench`` (b)-(f): co-simulation runs and what they are compared with.

* :func:`run_cosim_once`: one ``chatterfree run`` (:class:`~chatterfree.orchestrator.launch.harness.CosimProcess`)
  of the ring scenario (:func:`ring_scenario_toml`), its CPU sampled by
  :class:`~.benchprobes.CpuSampler`, its start-up followed from a Zenoh client of this
  process; :func:`measure_cosim` repeats it for every N, without and with recording;
* :func:`measure_lockstep_floor`: the bare lockstep of :mod:`.floor` for every N, and
  :func:`add_ratios`, every rate against it and against the RTT (:mod:`.benchrtt`);
* :func:`measure_startup`: ``chatterfree run paper`` from the command to its exit, and what
  one role process costs to start (:func:`~.benchprobes.measure_role_imports`);
* :func:`measure_big`: ring runs of N = 128, 256 and 512 (128 also spawned); :func:`measure_inproc`: the in-process engines.
"""

from __future__ import annotations

import math
import os
import secrets
import statistics
import subprocess
import sys
import time
from pathlib import Path

from .benchprobes import CpuSampler, measure_role_imports
from .benchrtt import _client_bus

BIG_N = (128, 256, 512)
BIG_SPAWNED_N = (128,)  # the big runs also made without the fork server (``--spawn``), for the start-up table
BIG_DURATION = 1.0


def log(msg: str) -> None:
    sys.stderr.write(f"bench: {msg}\n")
    sys.stderr.flush()


def _fmt(x, spec=".0f", none="–") -> str:
    return none if x is None else format(x, spec)


# ------------------------------------------------------------------------------ scenarios
def ring_layout(n: int) -> list[tuple[tuple[float, float, float], tuple[float, float]]]:
    """Each robot's (pose, offset): offsets on a circle with 1 m spacing (radius at least 2 m)
    around the leader, which starts at (0, -12) heading 0, and initial poses a little off their
    slots (deterministic)."""
    radius = max(2.0, n / (2.0 * math.pi))
    out = []
    for i in range(n):
        ang = 2.0 * math.pi * i / n
        ox, oy = radius * math.cos(ang), radius * math.sin(ang)
        jx, jy, jt = 0.3 * math.sin(1.7 * i + 0.4), 0.3 * math.cos(2.3 * i + 0.1), 0.1 * math.sin(0.9 * i + 1.3)
        out.append(((ox + jx, -12.0 + oy + jy, jt), (ox, oy)))
    return out


def ring_scenario_toml(n: int, duration: float, dt: float = 0.01, *, formation: str = "chained",
                       law: str = "continuous", discretisation: str = "implicit-network", name: str | None = None) -> str:
    """A valid scenario: N robots on a ring graph 1-2-...-N-1 (a path for N = 2, none for 1),
    robot 1 pinned, circle leader (radius 12, omega 1/3), laid out by :func:`ring_layout`."""
    from chatterfree.consensus.scenariobuild import ring_edges, ring_scenario_text

    ring_edges(n)  # refuses n < 1
    return ring_scenario_text(ring_layout(n), duration, dt=dt, name=name or f"bench-ring-{n}",
                              description=f"benchmark: {n} followers on a ring, robot 1 pinned, circle leader", seed=1,
                              formation=formation, law=law, discretisation=discretisation)


def ring_scenario(n: int, duration: float, **kw):
    from chatterfree.consensus.scenario import parse_scenario

    return parse_scenario(ring_scenario_toml(n, duration, **kw), f"<bench ring {n}>")


# ------------------------------------------------------------------------------ (c) co-sim
def run_cosim_once(n: int, duration: float, *, record: bool, workdir: Path, startup_timeout: float | None = None,
                   toml_text: str | None = None, name: str | None = None, spawn: bool = False,
                   deadline: float | None = None) -> dict:
    """One ``chatterfree run`` of the ring scenario (or of ``toml_text``) as a subprocess (with
    ``--spawn`` when ``spawn``: no fork server); returns its measurements: rates and CPU (see the
    module docstring), peak memory (the sum, and each role process's PSS and USS), the bytes the
    world (the router) received and sent per tick on its TCP connections, and the start-up split seen from a Zenoh client
    of this process (see :func:`startup_split`). ``deadline``: the world's tick deadline (``--deadline``; default 2 s)."""
    from chatterfree.orchestrator.launch.harness import CosimProcess
    from chatterfree.orchestrator.launch.plan import startup_timeout_for
    from chatterfree.transport import keys
    from chatterfree.transport.session import free_tcp_endpoint

    startup_timeout = startup_timeout_for(n) if startup_timeout is None else startup_timeout
    run_id = f"bench{n}{'r' if record else 'n'}-{secrets.token_hex(4)}"
    toml = workdir / f"{name or f'ring-{n}'}.toml"
    toml.write_text(toml_text if toml_text is not None else ring_scenario_toml(n, duration))
    out = workdir / run_id
    ep = free_tcp_endpoint()
    flags = ["--quiet", "--no-figures", "--startup-timeout", repr(startup_timeout), *([] if record else ["--no-record"]),
             *(["--spawn"] if spawn else []), *([] if deadline is None else ["--deadline", repr(deadline)])]
    load_before = os.getloadavg()[0]
    t_launch_boot = time.clock_gettime(time.CLOCK_BOOTTIME)
    t_launch = time.monotonic()
    proc = CosimProcess(toml, out, *flags, run_id=run_id, listen=ep)
    sampler = CpuSampler(proc.pid, period=0.05 if n <= 16 else 0.1, router_port=int(ep.rsplit(":", 1)[1]))
    sampler.start()
    items: list = []
    bus = None
    t_router = None
    try:
        deadline = time.monotonic() + startup_timeout + 30.0
        while bus is None:  # the world's router comes up after the orchestrator's and the world's imports
            if proc.poll() is not None:
                break
            try:
                bus = _client_bus(ep, run_id, open_timeout=0.5)
                t_router = time.monotonic()
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        if bus is not None:
            bus.watch(keys.done(run_id), "done")
            bus.watch_liveliness(keys.alive_prefix(run_id), "alive")
        try:
            result = proc.finish(startup_timeout + 10 * duration * max(1, n / 4) + 60)
        except subprocess.TimeoutExpired:
            result = proc.result()  # stopped at the deadline: a row that did not complete
        t_exit = time.monotonic()
        if bus is not None:
            items = bus.drain()
    finally:
        sampler.halt.set()
        sampler.join()
        if bus is not None:
            bus.close()
        proc.kill()  # nothing left of a finished run; a bench that failed leaves no process either
    t_done = [item.t_ns / 1e9 for item in items if item.tag == "done"]
    summary = result.summary or {}
    res: dict = {"n": n, "record": record, "loadavg_1min_before": load_before, "loadavg_1min_after": os.getloadavg()[0],
                 "exit_code": result.exit_code, "completed": bool(summary.get("completed")),
                 "ticks": None, "ticks_per_s": summary.get("ticks_per_s"), "wall_s": summary.get("wall_s"),
                 "missed_controls": (summary.get("missed_controls") or {}).get("count"),
                 "orchestrator_wall_s": summary.get("orchestrator_wall_s"), "launch_to_exit_s": t_exit - t_launch,
                 "peak_rss_mb": sampler.peak_rss_bytes / 2**20, "peak_pss_mb": sampler.peak_pss_bytes / 2**20,
                 "peak_processes": sampler.peak_processes, "launcher": summary.get("launcher")}
    res.update(_memory_per_role(sampler))
    if res["ticks_per_s"] and res["wall_s"]:
        res["ticks"] = int(round(res["ticks_per_s"] * res["wall_s"]))
    res["startup"] = startup_split(t_launch, t_router, items, t_done[0] if t_done else None, res["wall_s"], t_exit)
    spawned = sorted(t - t_launch_boot for t in sampler.created.values())
    res["startup"]["spawn_first"] = spawned[0] if spawned else None
    res["startup"]["spawn_last"] = spawned[-1] if spawned else None
    if not res["completed"]:
        res["stderr_tail"] = result.stderr[-400:]
        res["end_reason"] = summary.get("end_reason") or summary.get("summary_missing")
        res["stdout_tail"] = result.stdout[-400:]
    if t_done and res["wall_s"] and res["ticks"]:
        t1 = t_done[0]
        t0 = t1 - res["wall_s"]
        cpu = {}
        for pid, role in sampler.roles.items():
            c = sampler.cpu_between(pid, t0, t1)
            if c is not None:
                cpu[role] = c
        fol = [v for r, v in cpu.items() if r.startswith("follower")]
        ticks = res["ticks"]
        if fol:
            res["cpu_us_per_agent_tick"] = sum(fol) / ticks / n * 1e6
            res["followers_sampled"] = len(fol)
        for role in ("world", "leader", "record"):
            if role in cpu:
                res[f"cpu_us_per_tick_{role}"] = cpu[role] / ticks * 1e6
        res["cpu_total_share"] = sum(cpu.values()) / res["wall_s"]  # cores busy during the run
        traffic = sampler.traffic_between(t0, t1)
        if traffic is not None:
            res["router_read_bytes_per_tick"], res["router_written_bytes_per_tick"] = traffic[0] / ticks, traffic[1] / ticks
    return res


def _memory_per_role(sampler: CpuSampler) -> dict:
    """The median follower's peak PSS and USS in MB, and the world's, leader's and recorder's."""
    out: dict = {}
    by_role: dict[str, list[tuple[int, int]]] = {}
    for pid, mem in sampler.memory.items():
        role = sampler.roles.get(pid, "")
        by_role.setdefault("follower" if role.startswith("follower") else role, []).append(mem)
    for role in ("follower", "world", "leader", "record"):
        mems = by_role.get(role)
        out[f"pss_mb_{role}"] = None if not mems else statistics.median(m[0] for m in mems) / 2**20
        out[f"uss_mb_{role}"] = None if not mems else statistics.median(m[1] for m in mems) / 2**20
    out["followers_measured"] = len(by_role.get("follower", []))
    return out


def startup_split(t_launch: float, t_router: float | None, items: list, t_done: float | None, wall_s: float | None,
                  t_exit: float) -> dict:
    """Where the time from the command to its exit went, in s after the launch (monotonic clock).

    ``router_up``: this process's client could open a session with the world's router (the
    orchestrator's and the world's process start, imports and router); ``tokens_first`` /
    ``tokens_last``: the first and last liveliness token of the run's processes reached this
    client (every process started, imported and connected); ``first_tick``: the world's
    ``done`` minus its own loop time ``wall_s``, i.e. when it put clock 0 (the time from the
    last token to it is the world's start-up handshake; negative when a token, the
    orchestrator's for one, reached this client after clock 0); ``done``; ``exit``: the orchestrator
    exited (reports, MCAP closed, summary written). :func:`run_cosim_once` adds
    ``spawn_first`` / ``spawn_last``: when the orchestrator started its first and last role
    process (their creation times)."""
    seen: dict[str, float] = {}
    for item in items:
        if item.tag == "alive" and item.payload == b"PUT":
            seen.setdefault(item.key, item.t_ns / 1e9)  # a history subscriber may deliver a token twice
    tokens = sorted(seen.values())
    first_tick = None if t_done is None or wall_s is None else t_done - wall_s
    out: dict[str, float | int | None] = {"router_up": None if t_router is None else t_router - t_launch,
           "tokens": len(tokens),
           "tokens_first": tokens[0] - t_launch if tokens else None,
           "tokens_last": tokens[-1] - t_launch if tokens else None,
           "first_tick": None if first_tick is None else first_tick - t_launch,
           "done": None if t_done is None else t_done - t_launch,
           "exit": t_exit - t_launch}
    if tokens and first_tick is not None:
        out["handshake"] = first_tick - tokens[-1]
    if t_done is not None:
        out["shutdown"] = t_exit - t_done
    return out


def measure_cosim(ns, repeats: int, duration: float, workdir: Path) -> list[dict]:
    rows = []
    for n in ns:
        for record in (False, True):
            runs = []
            for r in range(repeats):
                res = run_cosim_once(n, duration, record=record, workdir=workdir)
                log(f"cosim N={n} record={record} #{r + 1}: {res.get('ticks_per_s') or 0:.0f} ticks/s, "
                    f"missed {res.get('missed_controls')}, cpu/agent/tick {res.get('cpu_us_per_agent_tick', float('nan')):.0f} us"
                    + ("" if res["completed"] else f" (NOT completed, exit {res['exit_code']})"))
                runs.append(res)
            rows.append(_combine(n, record, runs))
    return rows


def _med(runs, key):
    vals = [r[key] for r in runs if r.get(key) is not None]
    return statistics.median(vals) if vals else None


def _combine(n: int, record: bool, runs: list[dict]) -> dict:
    ok = [r for r in runs if r["completed"]] or runs
    row = {"n": n, "record": record, "repeats": len(runs), "completed": sum(r["completed"] for r in runs)}
    for key in ("ticks_per_s", "cpu_us_per_agent_tick", "cpu_us_per_tick_world", "cpu_us_per_tick_record",
                "cpu_us_per_tick_leader", "cpu_total_share", "launch_to_exit_s", "peak_rss_mb", "peak_pss_mb",
                *(f"{kind}_mb_{role}" for kind in ("pss", "uss") for role in ("follower", "world", "leader", "record")),
                "router_read_bytes_per_tick", "router_written_bytes_per_tick"):
        row[key] = _med(ok, key)
    row["startup"] = {key: _med([r["startup"] for r in ok], key)
                      for key in ("spawn_first", "spawn_last", "router_up", "tokens_first", "tokens_last", "handshake", "first_tick",
                                  "shutdown", "exit")}
    row["ticks_per_s_all"] = [r.get("ticks_per_s") for r in runs]
    row["launcher"] = next((r["launcher"] for r in runs if r.get("launcher")), None)
    row["missed_controls"] = sum(r.get("missed_controls") or 0 for r in runs)
    row["loadavg_1min"] = [(r["loadavg_1min_before"], r["loadavg_1min_after"]) for r in runs]
    return row


# ------------------------------------------------------------------------------ (b) the lockstep floor
def measure_lockstep_floor(ns, quick: bool) -> list[dict]:
    """The bare lockstep of :mod:`.floor` for each N: the rate each co-simulation row is compared to."""
    from .floor import measure_lockstep

    rows = []
    for n in ns:
        ticks = max(100, 2000 // n) if quick else max(300, min(3000, 12000 // n))
        load_before = os.getloadavg()[0]
        try:
            row = measure_lockstep(n, ticks)
        except RuntimeError as exc:
            row = {"n": n, "ticks": ticks, "ticks_per_s": None, "error": str(exc)}
        row["loadavg_1min"] = (load_before, os.getloadavg()[0])
        log(f"floor lockstep N={n}: " + (f"{row['ticks_per_s']:.0f} ticks/s, start-up {row['startup_s']:.1f} s, "
                                         f"{row['clock_resends']} clocks resent" if row["ticks_per_s"] else row["error"]))
        rows.append(row)
    return rows


def add_ratios(res: dict) -> None:
    """Every co-simulation row's rate against the lockstep floor of its N and against the RTT:
    ``x_floor`` = cosim ticks/s / floor ticks/s, ``period_over_rtt`` = tick period / median
    2-process round trip (the floor rows get the latter too)."""
    rtt_us = res["floor"]["two_process"]["median_us"]
    floor_by_n = {r["n"]: r.get("ticks_per_s") for r in res.get("lockstep_floor", [])}
    for r in res.get("lockstep_floor", []):
        r["period_over_rtt"] = None if not r.get("ticks_per_s") else (1e6 / r["ticks_per_s"]) / rtt_us
    for r in [*res.get("cosim", []), *res.get("big", [])]:
        tps, floor = r.get("ticks_per_s"), floor_by_n.get(r["n"])
        r["floor_ticks_per_s"] = floor
        r["x_floor"] = None if not (tps and floor) else tps / floor
        r["period_over_rtt"] = None if not tps else (1e6 / tps) / rtt_us


# ------------------------------------------------------------------------------ (d) start-up
PAPER = "paper"


def paper_toml(duration: float | None) -> str:
    """The built-in paper scenario as TOML, with its duration replaced when one is given."""
    from chatterfree.consensus.scenario import builtin_text, with_changes

    text = builtin_text(PAPER)
    return text if duration is None else with_changes(text, {"duration": duration}, PAPER).source


def measure_startup(repeats: int, duration: float | None, workdir: Path) -> dict:
    """``chatterfree run paper`` (recording on, figures off) from the command to its exit, split
    as :func:`startup_split` says, ``repeats`` times, and once more with ``--spawn`` (``spawned``);
    ``duration`` None is the paper's own 60 s."""
    from chatterfree.consensus.scenario import load_scenario

    n = load_scenario(PAPER).n
    runs = []
    for r in range(repeats):
        res = run_cosim_once(n, duration or 60.0, record=True, workdir=workdir, toml_text=paper_toml(duration), name=PAPER)
        st = res["startup"]
        log(f"start-up paper #{r + 1}: first tick at {_fmt(st['first_tick'], '.2f')} s, exit at {st['exit']:.2f} s "
            f"(router {_fmt(st['router_up'], '.2f')}, last token {_fmt(st['tokens_last'], '.2f')}, shutdown {_fmt(st.get('shutdown'), '.2f')})")
        runs.append(res)
    out = _combine(n, True, runs)
    spawned = run_cosim_once(n, duration or 60.0, record=True, workdir=workdir, toml_text=paper_toml(duration), name=PAPER, spawn=True)
    log(f"start-up paper --spawn: first tick at {_fmt(spawned['startup']['first_tick'], '.2f')} s, exit at {spawned['startup']['exit']:.2f} s")
    out["spawned"] = _combine(n, True, [spawned])
    out["scenario"] = PAPER
    out["duration_s"] = duration or 60.0
    out["roles"] = measure_role_imports(1 if repeats == 1 else 3)
    return out


# ------------------------------------------------------------------------------ (e) big swarms
BIG_DEADLINE_S_PER_ROBOT = 0.02  # one tick of N robots costs about N ms of CPU on 2 cores (1.5 s at N = 512)


def big_deadline(n: int) -> float:
    """The tick deadline of a big run: the default 2 s, or longer where a tick itself takes seconds
    on this machine (N = 512 missed 766 controls with 2 s, every tick still completing)."""
    return max(2.0, BIG_DEADLINE_S_PER_ROBOT * n)


def measure_big(ns, workdir: Path, spawned_ns=BIG_SPAWNED_N) -> list[dict]:
    """Ring runs of ``BIG_DURATION`` s with recording, one each, forked from the fork server, and
    for ``spawned_ns`` spawned too (``--spawn``): start-up, memory, rate, missed controls, bytes per tick."""
    rows = []
    for n, spawn in [(n, False) for n in ns] + [(n, True) for n in spawned_ns if n in ns]:
        res = run_cosim_once(n, BIG_DURATION, record=True, workdir=workdir, spawn=spawn, deadline=big_deadline(n))
        st = res["startup"]
        log(f"big N={n} ({res.get('launcher')}): {res.get('ticks_per_s') or 0:.0f} ticks/s, missed {res.get('missed_controls')}, "
            f"first tick at {_fmt(st['first_tick'], '.1f')} s, exit at {st['exit']:.1f} s, peak RSS {res['peak_rss_mb']:.0f} MB "
            f"(PSS {res['peak_pss_mb']:.0f} MB) over {res['peak_processes']} processes, follower PSS "
            f"{_fmt(res.get('pss_mb_follower'), '.1f')} MB USS {_fmt(res.get('uss_mb_follower'), '.1f')} MB, "
            f"load {res['loadavg_1min_before']:.1f}-{res['loadavg_1min_after']:.1f}"
            + ("" if res["completed"] else f" (NOT completed, exit {res['exit_code']}: {res.get('end_reason')}; "
                                           f"{res.get('stderr_tail', '')[-200:]} {res.get('stdout_tail', '')[-200:]})"))
        row = _combine(n, True, [res])
        row["duration_s"] = BIG_DURATION
        row["deadline_s"] = big_deadline(n)
        row["end_reason"] = res.get("end_reason")
        row["peak_processes"] = res["peak_processes"]
        row["exit_code"] = res["exit_code"]
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------ (f) in-process
def measure_inproc(ns, quick: bool) -> list[dict]:
    from chatterfree.consensus.engine import run_inproc
    from chatterfree.consensus.vectorized import run_vectorized

    # ticks per engine and N, so each timing takes a fraction of a second to a few seconds
    ref_ticks = {4: 300, 64: 40, 1024: 6} if quick else {4: 2000, 64: 200, 1024: 30}
    vec_ticks = {4: 500, 64: 500, 1024: 200} if quick else {4: 3000, 64: 3000, 1024: 1000}
    rows = []
    for n in ns:
        for engine, fn, table in (("reference", run_inproc, ref_ticks), ("vectorized", run_vectorized, vec_ticks)):
            ticks = table.get(n, 20)
            sc = ring_scenario(n, ticks * 0.01)
            stamps: list[float] = []

            def stamp(_k: int, stamps: list[float] = stamps) -> None:
                stamps.append(time.perf_counter())

            fn(sc, progress=stamp)
            # per-tick rate between the end of the first and of the last tick (no set-up cost)
            # ticks/s from the median tick time: robust to being preempted on a shared machine;
            # mean_ticks_per_s includes every stall
            wall = stamps[-1] - stamps[0]
            steps = [b - a for a, b in zip(stamps, stamps[1:])]
            tps = 1.0 / statistics.median(steps)
            rows.append({"n": n, "engine": engine, "ticks": ticks, "wall_s": wall, "ticks_per_s": tps,
                         "mean_ticks_per_s": (ticks - 1) / wall, "agent_ticks_per_s": tps * n})
            log(f"inproc {engine} N={n}: {tps:.0f} ticks/s, {tps * n:.3g} agent-ticks/s")
    return rows
