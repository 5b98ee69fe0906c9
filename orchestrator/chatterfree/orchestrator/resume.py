"""``chatterfree resume RUN_DIR``: go on with a run whose world (or whole swarm) was killed.

The run's log gives the state at the start of its last complete tick k (see
:mod:`chatterfree.consensus.resume`). ``--engine cosim`` starts a fresh swarm from there: its
world, leader and recorder read the resume point from the served run config, the recorder
writes ``run-2.mcap`` (linked to the first segment by its metadata) and rewrites
``summary.json`` for the whole run. ``--engine inproc`` runs ticks k..K in this process and
writes the same summary. Either way the trajectory of a deterministic scenario, and so its
``trajectory_sha256``, is that of the run never stopped. A run that cannot go on exactly is
refused (exit 2) with the reason.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from chatterfree.consensus.engine import run_inproc
from chatterfree.consensus.resume import Outage, ResumePoint, ResumeRefused
from chatterfree.consensus.summary import build_summary
from chatterfree.consensus.trace import Trace
from chatterfree.recorder.runlog import LoadedRun, load_run, segments
from chatterfree.runtime import exits
from chatterfree.runtime.exits import UsageError
from chatterfree.runtime.files import write_json

__all__ = ["resume_point", "resume_inproc", "resume_cosim"]


def resume_point(run: LoadedRun) -> ResumePoint:
    """The start of the last tick the log holds completely, or :class:`ResumeRefused`."""
    sc, b = run.scenario, run.builder
    done = b.done
    k = run.trace.ticks
    if done is not None and done.reason == "completed" and k == sc.ticks:
        raise ResumeRefused("the run completed: there is nothing to resume")
    if b.realtime:
        raise ResumeRefused("the run was on the wall clock (--realtime): which control arrived when cannot be replayed")
    if sc.topology.delay is not None:
        raise ResumeRefused("the scenario has a delay model: the states in flight at the cut are not in the log")
    user = sc.law.user
    if user is not None and user.has_sampled:
        raise ResumeRefused(f"the user law {user.entry} has a sampled() method, which may keep per-agent state the log "
                            "does not hold")
    while k > 0 and not b.clock_seen[k]:
        k -= 1  # the state of a tick is its clock: poses, who is in, the estimates
    if k == 0:
        raise ResumeRefused("the log holds no complete tick; start the run again")
    alive = tuple(bool(a) for a in b.alive[k])
    out = [i + 1 for i, a in enumerate(alive) if not a]
    if out:
        raise ResumeRefused(f"robots {out} were out of the run at tick {k}; when they would have rejoined cannot be replayed")
    hats = b.hats[k]
    if sc.feedforward == "estimated":
        known = [] if hats is None else [h for h in hats if h is not None]
        if hats is None or len(known) != len(hats):
            raise ResumeRefused(f"the clock of tick {k} lacks the followers' feed-forward estimates")
        hats_t = tuple((float(h[0]), float(h[1])) for h in known)
    else:
        hats_t = None
    outages = []
    for e in b.events:
        if e.get("type") == "inject" and int(e["k"]) <= k:
            edge = e.get("edge")
            outages.append(Outage(int(e["from_tick"]), None if e.get("to_tick") is None else int(e["to_tick"]),
                                  str(e["op"]), None if edge is None else (int(edge[0]), int(edge[1])),
                                  None if e.get("robot") is None else int(e["robot"])))
    poses = tuple((float(x), float(y), float(t)) for x, y, t in b.poses[k])
    previous = tuple((float(v), float(w)) for v, w in b.applied[k - 1])
    return ResumePoint(k, poses, previous, alive, hats_t, tuple(outages))


def _load(run_dir: Path) -> tuple[LoadedRun, ResumePoint]:
    log = run_dir / "run.mcap"
    if not log.is_file():
        raise UsageError(f"{run_dir}: no run.mcap (resume continues a co-simulation's log)")
    run = load_run(log)
    try:
        return run, resume_point(run)
    except ResumeRefused as exc:
        raise UsageError(f"cannot resume {run_dir}: {exc}") from None


def _joined(head: Trace, tail: Trace, k: int) -> Trace:
    """Ticks 0..k-1 of ``head`` followed by ``tail`` (which starts at tick k)."""
    return Trace(dt=head.dt, poses=np.concatenate([head.poses[:k], tail.poses]),
                 commanded=np.concatenate([head.commanded[:k], tail.commanded]),
                 applied=np.concatenate([head.applied[:k], tail.applied]),
                 leader=np.concatenate([head.leader[:k], tail.leader]),
                 edge_up=np.concatenate([head.edge_up[:k], tail.edge_up]),
                 pin_up=np.concatenate([head.pin_up[:k], tail.pin_up]),
                 events=[e for e in head.events if int(e["k"]) < k] + tail.events)


def resume_inproc(run_dir: Path, *, figures: bool = True) -> tuple[int, dict[str, Any]]:
    """Ticks k..K in this process; summary.json of the whole run."""
    run, point = _load(run_dir)
    sc = run.scenario
    t0 = time.perf_counter()
    tail = run_inproc(sc, start=point)
    trace = _joined(run.trace, tail, point.k)
    summary = build_summary(sc, trace, engine="inproc")
    summary.update({"completed": True, "end_reason": "completed", "resumed_at_tick": point.k,
                    "segments": [p.name for p in run.segments], "wall_s": time.perf_counter() - t0})
    _write(run_dir, summary, sc, trace, figures)
    return exits.OK, summary


def resume_cosim(run_dir: Path, *, startup_timeout: float, deadline: float, figures: bool = True, secure: bool = False,
                 insecure: bool = False, zenoh_config: str | None = None, run_id: str | None = None,
                 listen: str | None = None) -> tuple[int, dict[str, Any]]:
    """A fresh swarm from tick k; its recorder adds the next segment and the whole run's summary."""
    from .launch.local import check_capacity, run_local

    run, point = _load(run_dir)
    sc = run.scenario
    check_capacity(sc.n)
    n_seg = len(segments(run_dir / "run.mcap"))
    _keep_previous(run_dir, n_seg)
    code, summary = run_local(sc, run_dir, run_id=run_id, listen=listen, deadline=deadline, startup_timeout=startup_timeout,
                              zenoh_config=zenoh_config, figures=figures, mcap=True, settings={"resume": point.to_map()},
                              secure=secure, insecure=insecure, logs=f"logs-{n_seg + 1}",
                              say=lambda text: print(f"chatterfree resume: {text}", file=sys.stderr, flush=True))
    return code, summary


def _keep_previous(run_dir: Path, n_seg: int) -> None:
    """The interrupted segment's summary stays beside the new one as summary-N.json."""
    old, kept = run_dir / "summary.json", run_dir / f"summary-{n_seg}.json"
    if old.is_file() and not kept.exists():
        try:
            old.replace(kept)
        except OSError as exc:
            raise exits.RunAborted(f"cannot keep {old}: {exc.strerror or exc}") from None


def _write(run_dir: Path, summary: dict[str, Any], sc: Any, trace: Trace, figures: bool) -> None:
    n_seg = len(segments(run_dir / "run.mcap"))
    _keep_previous(run_dir, n_seg)
    try:
        write_json(run_dir / "summary.json", summary)
        if figures:
            from chatterfree.drawing.figures import write_run_figures

            write_run_figures(sc, trace, summary, run_dir)
    except OSError as exc:
        raise exits.RunAborted(f"cannot write to {run_dir}: {exc.strerror or exc}") from None


def add_resume_parser(sub: Any) -> None:
    from .argtypes import positive_float

    p = sub.add_parser("resume", help="continue a run whose world (or whole swarm) was killed, from its log")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run's output directory (holds run.mcap)")
    p.add_argument("--engine", default="cosim", choices=("cosim", "inproc"),
                   help="cosim: a fresh swarm from the last complete tick; inproc: the rest in this process (default cosim)")
    p.add_argument("--deadline", type=positive_float("--deadline"), default=2.0, help="cosim: seconds a tick waits for a control")
    p.add_argument("--startup-timeout", type=positive_float("--startup-timeout"), default=None,
                   help="cosim: seconds to wait for every process (default: as for run)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--zenoh-config", metavar="FILE", help="cosim: Zenoh JSON5 config passed to every process")
    p.add_argument("--secure", action="store_true", help="cosim: fresh credentials, mutual TLS and access control")
    p.add_argument("--run-id", default=None, help="cosim: run id of the resumed swarm (default: random)")
    p.add_argument("--listen", default=None, metavar="ENDPOINT", help="cosim: router endpoint (default tcp/127.0.0.1:<free port>)")


def cmd_resume(args: Any) -> int:
    from .launch.plan import startup_timeout_for

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise UsageError(f"{run_dir}: no such directory")
    if args.engine == "inproc":
        code, s = resume_inproc(run_dir, figures=not args.no_figures)
    else:
        run, _ = _load(run_dir)
        startup = args.startup_timeout if args.startup_timeout is not None else startup_timeout_for(run.scenario.n)
        code, s = resume_cosim(run_dir, startup_timeout=startup, deadline=args.deadline, figures=not args.no_figures,
                               secure=args.secure, zenoh_config=args.zenoh_config, run_id=args.run_id, listen=args.listen)
    state = "completed" if s.get("completed") else f"stopped at tick {s.get('stopped_at_tick')}: {s.get('end_reason')}"
    print(f"{s.get('scenario')} resumed at tick {s.get('resumed_at_tick')} ({args.engine}): {state}, "
          f"trajectory_sha256 {s.get('trajectory_sha256')}; wrote {run_dir / 'summary.json'} (exit code {code})")
    return code
