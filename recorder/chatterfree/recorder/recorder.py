"""The recorder: takes the world's per-tick messages, writes DIR/run.mcap, and the summary.

It reads ``clock`` and ``applied`` (one message each per tick, whatever N), the world's
events, ``done``, injections and every process's report; never the N controls of a tick.
The wire channels of the MCAP hold each message exactly as it crossed Zenoh. When the world
says ``done`` (and the reports are in, or a few seconds passed) it rebuilds the Trace with
the same :class:`TraceBuilder` as ``chatterfree summarize``, writes ``summary.json``, then the
Foxglove viewer channels and the figures. The MCAP file is finished on every exit path.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from chatterfree.consensus.scenario import Scenario
from chatterfree.consensus.trace import Trace
from chatterfree.runtime import exits
from chatterfree.runtime.files import write_json
from chatterfree.runtime.held import Held
from chatterfree.runtime.process import RoleConfig, RunSetup, run_process
from chatterfree.runtime.role import Outbox, Role, Sub
from chatterfree.runtime.say import say
from chatterfree.runtime.worldwatch import WorldWatch
from chatterfree.transport import keys, wire
from chatterfree.transport.link import Item

from .mcapfile import LogWriteError, RunLogWriter
from .runlog import degraded, prefill, run_summary
from .tracebuild import TraceBuilder

__all__ = ["RecorderConfig", "Recorder", "RunOutputs", "main", "scenario_meta"]

REPORTS_GRACE_S = 3.0  # after done, how long to wait for the processes' reports
RECOVER_GRACE_S = 30.0  # after done, how long to wait for ticks still being fetched from the world's cache
STOP_GRACE_S = 1.0  # after SIGTERM or the world's loss, how long to look for done
MAX_UNVOUCHED = 4096  # samples held until their author's token is seen; beyond that they are refused


def scenario_meta(sc: Scenario) -> dict[str, str]:
    return {"name": sc.name, "origin": sc.origin, "robots": str(sc.n), "dt": repr(sc.dt), "duration": repr(sc.duration),
            "law": sc.law.kind, "discretisation": sc.law.discretisation, "formation": sc.formation.kind, "seed": str(sc.seed)}


@dataclass(frozen=True)
class RunOutputs:
    """What the recorder writes besides the wire channels once the run is over. The drawing
    layer sits above the roles, so the command that starts the recorder hands these in
    (``chatterfree.drawing.outputs.recorder_outputs``); without them only the wire channels
    and summary.json are written."""

    log_channels: Callable[[RunLogWriter, Scenario, Trace], None] | None = None  # into run.mcap, before it closes
    files: Callable[[Scenario, Trace, dict[str, object], Path], object] | None = None  # the figures, into the output directory


@dataclass(frozen=True)
class RecorderConfig:
    run: str
    out: Path
    mcap: bool = True
    figures: bool = True
    idle_timeout: float = 30.0
    version: str = "0"
    settings: dict[str, object] = field(default_factory=dict)
    first_tick: int = 0  # a resumed run's first tick; the builder holds the ticks before it


class Recorder(Role):
    role = "record"

    def __init__(self, cfg: RecorderConfig, sc: Scenario, out: Outbox, *, now: Callable[[], float] = time.monotonic,
                 log: RunLogWriter | None = None, builder: TraceBuilder | None = None, outputs: RunOutputs = RunOutputs()) -> None:
        super().__init__(out, wire.Ctx(robots=sc.n, edges=len(sc.edge_list)), now)
        self.cfg, self.sc = cfg, sc
        self.head = keys.prefix(cfg.run) + "/"
        self.log = log
        self.outputs = outputs
        self.log_error: str | None = None
        self.builder = builder if builder is not None else TraceBuilder(sc)
        self.expected_reports = {f"follower/{i}" for i in range(1, sc.n + 1)} | {"leader/0", "world/0"}
        self.last_item = now()
        self.ending_at: float | None = None  # when to stop waiting (after done, SIGTERM, or the world's loss)
        self.world_lost = False
        self.recover_until: float | None = None
        self.world = WorldWatch(cfg.run, sc.ticks, now)
        self.interrupted = False
        self.summary: dict[str, object] = {}
        self.waiting_on = "applied"
        for tag, cls in (("clock", wire.Clock), ("applied", wire.Applied), ("event", wire.Event), ("done", wire.Done),
                         ("report", wire.Report), ("inject", wire.Inject)):
            self.on(tag, cls, self.on_message)
        self.on_tokens("alive", self.on_token)
        self.sessions: dict[tuple[str, int], set[str]] = {}  # every session each role instance had
        # samples whose author's token has not been seen yet (decided when a token arrives)
        self.unvouched: Held[tuple[wire.Message, Item]] = Held(MAX_UNVOUCHED)

    def subscriptions(self) -> list[Sub]:
        run, n = self.cfg.run, self.sc.n
        return [Sub(keys.clock(run), "clock", "recover", capacity=4096), Sub(keys.applied(run), "applied", "recover", capacity=4096),
                Sub(keys.event(run), "event", "recover", capacity=4096 + 16 * n), Sub(keys.done(run), "done", "watch"),
                Sub(f"{keys.prefix(run)}/report/**", "report", "watch"), Sub(keys.inject(run), "inject", "watch"),
                Sub(keys.alive_prefix(run), "alive", "tokens")]

    def on_message(self, msg: wire.Message, item: Item) -> None:
        self.last_item = self.now()
        topic = item.key[len(self.head):]
        if isinstance(msg, wire.Report) and topic != f"report/{msg.role}/{msg.id}":
            self.rejected.count("id_key_mismatch")
            return
        # the world's messages from the world's session, a report from its own process's
        author = (msg.role, msg.id) if isinstance(msg, wire.Report) else None if isinstance(msg, wire.Inject) else ("world", 0)
        if author is not None and item.source not in self.sessions.get(author, ()):
            # a sample and its author's liveliness token travel on different paths: the world
            # can start before our token history query has answered
            if author not in self.sessions and self.unvouched.hold((msg, item)):
                return
            self.rejected.count("wrong_source")
            return
        if isinstance(msg, wire.Done):
            why = self.world.refuse_done(msg, item.source, self.builder.latest_clock)
            if why is not None:
                self.rejected.count(why)
                return
        if not isinstance(msg, wire.Inject):
            why = self.builder.add(msg)
            if why is not None:
                self.rejected.count(why)
                return
        self._write(topic, item.payload, getattr(msg, "k", self.builder.latest_clock))
        if isinstance(msg, wire.Done) and self.recover_until is None:
            self.recover_until = self.now() + RECOVER_GRACE_S
            self.ending_at = self.now() + REPORTS_GRACE_S
        if self.builder.done is not None and self.complete():
            self.close_run()

    def complete(self) -> bool:
        """Every report in, and every tick up to the world's last one."""
        done = self.builder.done
        return (done is not None and self.expected_reports <= set(self.builder.reports)
                and self.builder.progress().complete_ticks >= done.k)

    def _write(self, topic: str, payload: bytes, k: int) -> None:
        if self.log is None:
            return
        try:
            self.log.write_wire(topic, payload, int(round(max(k, 0) * self.sc.dt * 1e9)), time.time_ns())
        except LogWriteError as exc:
            self.log_error = str(exc)
            say(f"recorder: stopped writing the log: {exc}")
            self.log = None

    def on_token(self, key: str, present: bool) -> None:
        parsed = keys.parse_alive(self.cfg.run, key)
        if parsed is None:
            return
        if present:
            self.sessions.setdefault((parsed[0], parsed[1]), set()).add(parsed[2])
        if parsed[0] == "world":
            self.on_world(key, present)
        if present:
            for msg, item in self.unvouched.release():  # in arrival order; those of an author still unknown wait on
                self.on_message(msg, item)

    def on_world(self, key: str, present: bool) -> None:
        self.world.on_token(key, present)
        if not present and self.ending_at is None:
            self.world_lost = True
            self.ending_at = self.now() + STOP_GRACE_S

    def stop(self) -> None:
        # the world is stopping too: listen a moment longer for its done and the reports
        self.interrupted = True
        if self.ending_at is None or self.ending_at > self.now() + STOP_GRACE_S:
            self.ending_at = self.now() + STOP_GRACE_S

    def deadline(self) -> float | None:
        return self.ending_at if self.ending_at is not None else self.last_item + self.cfg.idle_timeout

    def on_time(self) -> None:
        now = self.now()
        if now < (self.deadline() or math.inf):
            return
        done = self.builder.done
        if (done is not None and self.recover_until is not None and now < self.recover_until and not self.interrupted
                and self.builder.progress().complete_ticks < done.k):
            self.ending_at = min(self.recover_until, now + 0.5)  # ticks are still coming back from the cache
            return
        self.close_run()

    # ------------------------------------------------------------------ the end of the run
    def close_run(self) -> None:
        if self.finished:
            return
        unheard = len(self.unvouched.release())
        if unheard:
            self.rejected.count("wrong_source", unheard)  # no token of their author ever came
        sc, b = self.sc, self.builder
        own = self.report()
        b.add(own)
        self._write("report/record/0", wire.encode(own), b.latest_clock)
        trace = b.finish()
        no_done = "interrupted" if self.interrupted else "world_lost" if self.world_lost else "no_done_message"
        summary = run_summary(sc, trace, b, no_done=no_done, first_tick=self.cfg.first_tick)
        if self.log_error:
            summary["log_error"] = self.log_error
        self.summary = summary
        out = self.cfg.out
        try:
            write_json(out / "summary.json", summary)
        except OSError as exc:
            say(f"recorder: cannot write {out / 'summary.json'}: {exc.strerror or exc}")
            self.summary["summary_error"] = str(exc)
        if self.log is not None:
            if self.outputs.log_channels is not None:
                try:
                    self.outputs.log_channels(self.log, sc, trace)
                except LogWriteError as exc:
                    self.log_error = str(exc)
                    say(f"recorder: could not finish the log: {exc}")
            self.log.close()
        if (self.cfg.figures and self.outputs.files is not None and summary.get("completed") and trace.ticks > 0
                and "summary_error" not in self.summary):
            try:
                self.outputs.files(sc, trace, summary, out)
            except OSError as exc:
                say(f"recorder: cannot write the figures: {exc.strerror or exc}")
        if self.interrupted:
            self.finish(exits.INTERRUPTED)
        elif not summary.get("completed") or self.log_error or "summary_error" in self.summary:
            self.finish(exits.ABORTED)
        else:
            self.finish(exits.DEGRADED if degraded(summary) else exits.OK)

    def report(self) -> wire.Report:
        return wire.report("record", 0, self.rejected.as_dict(), {"log_error": self.log_error} if self.log_error else {})


def build(cfg: RoleConfig, setup: RunSetup, out: Outbox, link: object, outputs: RunOutputs = RunOutputs()) -> Recorder:
    from chatterfree import __version__

    sc = setup.scenario
    dest = Path(str(cfg.extra["out"]))
    try:
        dest.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise exits.RunAborted(f"--out {dest}: cannot create directory ({exc.strerror})") from None
    rcfg = RecorderConfig(run=cfg.connection.run, out=dest, mcap=bool(cfg.extra.get("mcap", True)),
                          figures=bool(cfg.extra.get("figures", True)), idle_timeout=max(30.0, cfg.startup_timeout),
                          version=__version__)
    resume = setup.setting("resume", None)
    first = int(resume["k"]) if isinstance(resume, dict) else 0
    rcfg = replace(rcfg, first_tick=first)
    builder = TraceBuilder(sc)
    path, extra = dest / "run.mcap", {}
    if first:
        # a resumed run: its log is the next segment, and the run so far comes from the earlier ones
        try:
            earlier = prefill(builder, path, first)
        except exits.UsageError as exc:
            raise exits.RunAborted(f"cannot resume the log: {exc}") from None
        path = path.with_name(f"run-{len(earlier) + 1}.mcap")
        extra = {"first_tick": str(first), "continues": earlier[-1].name}
    log = None
    if rcfg.mcap:
        try:
            log = RunLogWriter(path, scenario_toml=sc.source, scenario_meta=scenario_meta(sc), version=__version__,
                               robots=sc.n, dt=sc.dt, offsets=sc.offsets, edges=sc.edge_list,
                               obstacles=[(o.center[0], o.center[1], o.radius) for o in sc.obstacles], extra_meta=extra)
        except LogWriteError as exc:
            raise exits.RunAborted(str(exc)) from None
    return Recorder(rcfg, sc, out, log=log, builder=builder, outputs=outputs)


def main(cfg: RoleConfig, outputs: RunOutputs = RunOutputs()) -> int:
    return run_process(cfg, lambda c, s, o, link: build(c, s, o, link, outputs))
