"""The recorder process: subscribes to every key of the run and writes DIR/run.mcap.

Wire channels hold each valid message exactly as it crossed Zenoh; viewer channels (Foxglove
protobuf and JSON) are derived per tick. From the same messages it rebuilds the Trace and
writes summary.json (and the figures) when the world says ``done``. Its callbacks only
enqueue; writing happens in this loop, and the MCAP file is closed on every exit path.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from chatterfree import __version__
from chatterfree.consensus.metrics import formation_errors
from chatterfree.consensus.summary import build_summary
from chatterfree.transport import keys, wire
from chatterfree.transport.bus import DELETE

from . import errors
from .outputs import write_json, write_run_figures
from .roles import fetch_run_config
from .tracebuild import TraceBuilder


def scenario_meta(sc) -> dict[str, str]:
    return {
        "name": sc.name,
        "origin": sc.origin,
        "robots": str(sc.n),
        "dt": repr(sc.dt),
        "duration": repr(sc.duration),
        "law": sc.law.kind,
        "discretisation": sc.law.discretisation,
        "formation": sc.formation.kind,
        "seed": str(sc.seed),
    }


def open_log(path: Path, sc):
    from .mcap_log import RunLogWriter

    return RunLogWriter(
        path,
        scenario_toml=sc.source,
        scenario_meta=scenario_meta(sc),
        version=__version__,
        robots=sc.n,
        offsets=sc.offsets,
        edges=sc.edge_list,
        obstacles=[(o.center[0], o.center[1], o.radius) for o in sc.obstacles],
        dt=sc.dt,
        viewer_every=max(1, int(round(0.02 / sc.dt))),
    )


REPLAY_WINDOW = 100  # ticks


def run_recorder(args, bus, stop) -> int:
    run = args.run
    sc, record = fetch_run_config(bus, run, args.startup_timeout)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n = sc.n
    head = keys.prefix(run) + "/"
    bus.subscribe(keys.all_keys(run), "wire")
    bus.watch_liveliness(keys.alive(run, "world", 0), "world")
    log = open_log(out / "run.mcap", sc) if record and not args.no_mcap else None
    builder = TraceBuilder(sc)
    rejected: dict[str, int] = {}
    expected_reports = {f"follower/{i}" for i in range(1, n + 1)} | {"leader/0", "world/0"}
    bus.declare_token(keys.alive(run, "record", 0))
    last_k = 0
    idle = max(30.0, 3 * args.deadline, args.startup_timeout)
    world_lost = False
    wait_reports_until = None
    offsets = np.asarray(sc.offsets)
    own = None
    summary: dict = {}
    try:
        last_item = time.monotonic()
        while True:
            if stop and wait_reports_until is None:
                # SIGINT/SIGTERM: the world is stopping too; keep listening a moment for its
                # done and the reports (the orchestrator grants GRACE_S before SIGKILL)
                wait_reports_until = time.monotonic() + 1.0
            if wait_reports_until is not None and (expected_reports <= set(builder.reports) or time.monotonic() > wait_reports_until):
                break
            # short polls: a signal does not interrupt a blocking queue get
            item = bus.get(0.5)
            if item is None:
                if wait_reports_until is None and time.monotonic() - last_item > idle:
                    break  # nothing for `idle` seconds: the run is gone
                continue
            last_item = time.monotonic()
            if item.tag == "world":
                if item.payload == DELETE and wait_reports_until is None:
                    world_lost = True
                    wait_reports_until = time.monotonic() + 1.0
                continue
            topic = item.key[len(head):] if item.key.startswith(head) else item.key
            try:
                msg = wire.decode(item.payload, None, robots=n, edges=len(sc.edge_list))
            except wire.WireError as exc:
                rejected[exc.reason] = rejected.get(exc.reason, 0) + 1
                if sum(rejected.values()) <= 10:
                    print(f"recorder: rejected a message on {topic}: {exc}", flush=True)
                continue
            if not _topic_matches(topic, msg):
                rejected["kind_key_mismatch"] = rejected.get("kind_key_mismatch", 0) + 1
                continue
            k = msg.get("k")
            if isinstance(k, int):
                # replays and far-future ticks: the world's messages of tick k reach us before
                # clock(k+1) on the one router link, so nothing legitimate is REPLAY_WINDOW
                # ticks behind the clock; a done is never behind it at all
                behind = builder.latest_clock - (1 if msg["kind"] == "done" else REPLAY_WINDOW)
                if k < behind:
                    rejected["stale_tick"] = rejected.get("stale_tick", 0) + 1
                    continue
                if k > sc.ticks:
                    rejected["future_tick"] = rejected.get("future_tick", 0) + 1
                    continue
                last_k = max(last_k, min(k, sc.ticks))
            log_ns = int(round((k if isinstance(k, int) else last_k) * sc.dt * 1e9))
            if not builder.add(topic, msg):
                rejected["replayed_or_ahead"] = rejected.get("replayed_or_ahead", 0) + 1
                continue
            if log is not None:
                log.write_wire(topic, item.payload, log_ns, time.time_ns())
                kind = msg["kind"]
                if kind == "applied" and msg["k"] < sc.ticks:
                    _write_tick(log, builder, msg["k"], sc, offsets)
                elif kind == "event":
                    text = f"{msg['type']}: " + ", ".join(f"{a}={b}" for a, b in msg["detail"].items())
                    log.write_event(msg["k"], msg["k"] * sc.dt, msg["type"], msg["level"], text, msg["detail"])
            if msg["kind"] == "done" and wait_reports_until is None:
                wait_reports_until = time.monotonic() + 3.0
        own = wire.encode(wire.report_msg("record", 0, rejected, {}))
        builder.add("report/record/0", wire.decode(own, "report"))
        if log is not None:
            log.write_wire("report/record/0", own, int(round(last_k * sc.dt * 1e9)), time.time_ns())
        trace = builder.finish()
        summary = build_summary(sc, trace, engine="cosim")
        done = builder.done
        # a forged done can claim completion; the trace itself must reach the last tick too
        summary["completed"] = bool(done and done["reason"] == "completed" and trace.ticks == sc.ticks)
        summary["end_reason"] = done["reason"] if done else ("interrupted" if stop else "world_lost" if world_lost else "no_done_message")
        summary["log_matches_world"] = bool(done and done["sha256"] == summary["trajectory_sha256"] and done["k"] == trace.ticks)
        world = builder.reports.get("world/0")
        if world:
            summary["wall_s"] = world["extra"].get("wall_s")
            summary["ticks_per_s"] = world["extra"].get("ticks_per_s")
        write_json(out / "summary.json", summary)
        if log is not None:
            log.close()
        if not args.no_figures and summary["completed"] and trace.ticks > 0:
            write_run_figures(sc, trace, summary, out)
    finally:
        if log is not None:
            log.close()
    if own is not None:
        bus.put(keys.report(run, "record", 0), own)
    if stop:
        return errors.INTERRUPTED
    return errors.OK if summary.get("completed") else errors.ABORTED


_KIND_OF_TOPIC = {"clock": "clock", "leader": "leader", "feedforward": "feedforward", "applied": "applied", "event": "event",
                  "inject": "inject", "done": "done"}


def _topic_matches(topic: str, msg: dict) -> bool:
    """A message counts only on its own key: state/<i> carries state of robot i, and so on."""
    head, _, tail = topic.partition("/")
    kind = msg["kind"]
    if head in ("state", "control", "share"):
        return kind == head and tail == str(msg.get("id"))
    if head == "report":
        return kind == "report" and tail == f"{msg['role']}/{msg['id']}"
    return _KIND_OF_TOPIC.get(topic) == kind


def _write_tick(log, b: TraceBuilder, k: int, sc, offsets) -> None:
    poses = b.poses[k]
    lead = b.leader[k]
    if np.isnan(poses).any() or np.isnan(lead).any():
        return
    err = formation_errors(poses[None], lead[None], offsets)[0]
    log.write_tick(k, k * sc.dt, poses, lead, b.applied[k], b.edge_up[k], b.pin_up[k], err)
