"""chatterfree from Python: load a scenario, change it, run it in any engine, read a run log.

::

    import chatterfree

    sc = chatterfree.load("paper").with_changes({"law.gamma": 0.7, "dt": 0.05})
    res = chatterfree.run(sc, engine="vectorized")       # or "inproc", or "cosim" (one process per robot)
    res.summary["final_formation_error"]                 # summary.json as a dict
    res.trace.time, res.trace.poses, res.trace.applied   # numpy arrays
    res.to_dataframe()                                   # one row per tick and robot (needs pandas)
    chatterfree.open_log("runs/x/run.mcap")              # the same Result from a co-simulation's log

Everything here is also a name of the ``chatterfree`` package itself (``chatterfree.run``), imported
on first use: ``import chatterfree`` alone loads no Zenoh, Rerun or matplotlib. Bad input raises
the errors the command line prints: :class:`ScenarioError` (a scenario, with the key), ``ValueError``
(an argument), :class:`VectorizedUnsupported`, ``chatterfree.runtime.exits.UsageError`` (a log with no tick).

Your own controller is a class named in the scenario (``[law] kind = "python"``); its protocol is
:class:`UserLawProtocol`, and :func:`implicit_feedback` is the chatter-free sampled evaluation it
may call.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from chatterfree.consensus.scenario import Scenario, ScenarioError, load_scenario
from chatterfree.consensus.trace import Trace
from chatterfree.consensus.userlaw import UserLawError, implicit_feedback
from chatterfree.consensus.vectorized import VectorizedUnsupported

if TYPE_CHECKING:
    from collections.abc import Callable

    import pandas

__all__ = ["ENGINES", "load", "run", "open_log", "Result", "RunTrace", "Scenario", "ScenarioError", "UserLawError",
           "VectorizedUnsupported", "UserLawProtocol", "implicit_feedback"]

ENGINES = ("inproc", "vectorized", "cosim")


def load(scenario: str | os.PathLike[str]) -> Scenario:
    """A built-in scenario by name (``"paper"``; ``chatterfree scenarios`` lists them) or a TOML file.

    Change it with :meth:`Scenario.with_changes`: ``load("paper").with_changes({"dt": 0.05})``
    returns a new scenario, validated exactly like a file (a :class:`ScenarioError` names the key).
    """
    return load_scenario(os.fspath(scenario))


@dataclass(frozen=True, eq=False)
class RunTrace:
    """The arrays of a run of K ticks and N robots (robot ids 1..N are indices 0..N-1).

    time:      (K+1,)      sim time t_k = k * dt of ticks 0..K, in s
    poses:     (K+1, N, 3) world pose [x (m), y (m), theta (rad, unwrapped)] at ticks 0..K
    leader:    (K+1, 5)    the leader's reference [x0, y0, theta0, v0, omega0] at ticks 0..K
    applied:   (K, N, 2)   [v (m/s), omega (rad/s)] the world integrated over tick k (after limits)
    commanded: (K, N, 2)   what each follower sent for tick k (NaN where no control arrived)
    edges:     E pairs     the scenario's edges (i, j), the columns of ``edge_up``
    edge_up:   (K, E) bool link state of each edge during tick k
    pin_up:    (K, N) bool whether robot i heard the leader during tick k
    events:    list of dicts {"k": tick, "type": ...}: topology changes, clipping, faults
    """

    dt: float
    time: np.ndarray
    poses: np.ndarray
    leader: np.ndarray
    applied: np.ndarray
    commanded: np.ndarray
    edges: tuple[tuple[int, int], ...]
    edge_up: np.ndarray
    pin_up: np.ndarray
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ticks(self) -> int:
        return int(self.applied.shape[0])

    @property
    def robots(self) -> int:
        return int(self.poses.shape[1])

    @classmethod
    def of(cls, trace: Trace, sc: Scenario) -> RunTrace:
        return cls(dt=trace.dt, time=trace.times, poses=trace.poses, leader=trace.leader, applied=trace.applied,
                   commanded=trace.commanded, edges=tuple(sc.edge_list), edge_up=trace.edge_up, pin_up=trace.pin_up,
                   events=list(trace.events))


@dataclass(frozen=True, eq=False)
class Result:
    """One run: its scenario, ``summary`` (the summary.json dict) and ``trace`` (:class:`RunTrace`).

    ``exit_code`` is what ``chatterfree run`` would exit with (0 ok, 3 degraded, 4 aborted,
    5 interrupted; None for a log); ``out`` is where its files are (None if nothing was kept).
    """

    scenario: Scenario
    summary: dict[str, Any]
    trace: RunTrace
    engine: str
    exit_code: int | None = None
    out: Path | None = None

    def to_dataframe(self) -> pandas.DataFrame:
        """The run as a long table, one row per tick k = 0..K and robot (needs pandas: the ``pandas`` extra).

        Columns: k, t (s), robot, x, y (m), theta (rad), error (m, distance from the leader plus
        the robot's offset), v, omega (applied over tick k; NaN at the last tick, which has no
        input), v_cmd, omega_cmd (commanded), leader_x, leader_y, leader_theta.
        """
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("Result.to_dataframe needs pandas: pip install 'chatterfree[pandas]'") from None
        from chatterfree.consensus.metrics import formation_errors

        tr = self.trace
        k_count, n = tr.poses.shape[0], tr.robots
        pad = np.full((1, n, 2), np.nan)
        applied = np.concatenate([tr.applied, pad])
        commanded = np.concatenate([tr.commanded, pad])
        err = formation_errors(tr.poses, tr.leader, self.scenario.offsets)
        ticks = np.repeat(np.arange(k_count), n)
        return pd.DataFrame({
            "k": ticks,
            "t": np.repeat(tr.time, n),
            "robot": np.tile(np.arange(1, n + 1), k_count),
            "x": tr.poses[:, :, 0].ravel(),
            "y": tr.poses[:, :, 1].ravel(),
            "theta": tr.poses[:, :, 2].ravel(),
            "error": err.ravel(),
            "v": applied[:, :, 0].ravel(),
            "omega": applied[:, :, 1].ravel(),
            "v_cmd": commanded[:, :, 0].ravel(),
            "omega_cmd": commanded[:, :, 1].ravel(),
            "leader_x": np.repeat(tr.leader[:, 0], n),
            "leader_y": np.repeat(tr.leader[:, 1], n),
            "leader_theta": np.repeat(tr.leader[:, 2], n),
        })


def run(scenario: Scenario | str | os.PathLike[str], engine: str = "inproc", out: str | os.PathLike[str] | None = None, *,
        figures: bool = False, deadline: float = 2.0, progress: Callable[[int], None] | None = None) -> Result:
    """Run a scenario (a :class:`Scenario`, a built-in name or a TOML path) and return its :class:`Result`.

    engine: ``"inproc"`` (one loop, agent by agent: the reference), ``"vectorized"`` (one loop, all
    agents at once with numpy; same trajectory, refuses what it cannot reproduce with
    :class:`VectorizedUnsupported`) or ``"cosim"`` (one OS process per robot over Zenoh, as
    ``chatterfree run``; call it from the main thread).

    out: a directory for summary.json, scenario.toml (and run.mcap, logs/ for cosim; the PNG
    figures with ``figures=True``); None keeps nothing on disk. ``deadline``: cosim, seconds a
    tick waits for a control. ``progress(k)`` is called as ticks complete.
    """
    sc = scenario if isinstance(scenario, Scenario) else load(scenario)
    if engine not in ENGINES:
        raise ValueError(f"engine {engine!r}: expected one of {', '.join(ENGINES)}")
    if engine == "cosim":
        return _run_cosim(sc, out, figures=figures, deadline=deadline, progress=progress)
    from chatterfree.orchestrator.inproc import run_engine, write_outputs
    from chatterfree.runtime.files import prepare_out_dir

    if engine == "vectorized":
        from chatterfree.consensus.vectorized import check_supported

        check_supported(sc)
    out_dir = prepare_out_dir(out) if out is not None else None
    trace, summary = run_engine(sc, engine, progress=progress)
    if out_dir is not None:
        write_outputs(sc, trace, summary, out_dir, figures=figures)
    return Result(sc, summary, RunTrace.of(trace, sc), engine, exit_code=0, out=out_dir)


def _run_cosim(sc: Scenario, out: str | os.PathLike[str] | None, *, figures: bool, deadline: float,
               progress: Callable[[int], None] | None) -> Result:
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("run(engine='cosim') must be called from the main thread (it handles SIGINT and SIGTERM for its processes)")
    from chatterfree.orchestrator.launch.local import check_capacity, run_local
    from chatterfree.orchestrator.launch.plan import startup_timeout_for
    from chatterfree.recorder.runlog import load_run
    from chatterfree.runtime.exits import RunAborted
    from chatterfree.runtime.files import prepare_out_dir

    check_capacity(sc.n)
    scratch: str | None = None  # a directory of our own, removed afterwards
    target: str | os.PathLike[str]
    if out is None:
        scratch = target = tempfile.mkdtemp(prefix="chatterfree-")
    else:
        target = out
    try:
        out_dir = prepare_out_dir(target)
        code, summary = run_local(sc, out_dir, run_id=None, listen=None, deadline=deadline, startup_timeout=startup_timeout_for(sc.n),
                                  zenoh_config=None, figures=figures, mcap=True, progress=progress)
        log = out_dir / "run.mcap"
        if not log.is_file():
            why = summary.get("summary_missing") or summary.get("end_reason", "unknown")
            raise RunAborted(f"the co-simulation left no run log in {out_dir} (exit code {code}): {why}")
        loaded = load_run(log)
        return Result(sc, summary, RunTrace.of(loaded.trace, loaded.scenario), "cosim", exit_code=code,
                      out=None if scratch else out_dir)
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def open_log(path: str | os.PathLike[str]) -> Result:
    """The :class:`Result` of a co-simulation from its ``run.mcap`` alone (as ``chatterfree summarize``).

    A log cut short by a crash gives its complete prefix. The log's scenario is loaded as it
    was run (a user law's entry must be importable here too). A log with no readable tick raises
    ``chatterfree.runtime.exits.UsageError`` with the line ``summarize`` prints (``PATH: no tick could be read (why)``).
    """
    from chatterfree.recorder.runlog import load_ticks, run_summary

    loaded = load_ticks(os.fspath(path))
    summary = run_summary(loaded.scenario, loaded.trace, loaded.builder)
    return Result(loaded.scenario, summary, RunTrace.of(loaded.trace, loaded.scenario), "cosim", exit_code=None,
                  out=Path(path).resolve().parent)


class UserLawProtocol(Protocol):
    """What a ``[law] kind = "python"`` class provides (``entry = "package.module:ClassName"``).

    The class is built once per agent as ``ClassName(**params)`` from ``[law.params]`` (numbers,
    strings, booleans, arrays of numbers as tuples), in every follower process and in the
    in-process engines alike; per-agent state lives in the instance.

    ``phi(e, channel)`` (required): the feedback of eq. (6) on channel 0 (u1) or 1 (u2), with
    u_i = u_0 - phi(e_i); pure, non-decreasing, phi(0) = 0.

    ``sampled(e, channel, h, kappa, gershgorin)`` (optional): the value that replaces phi(e) for a
    tick of length h; called once per channel and tick, channel 0 first, so it may keep state.
    Without it, ``[law] discretisation`` applies: ``explicit`` (phi(e)) or ``implicit-network``
    (:func:`implicit_feedback` with c = h * gershgorin, the default: chatter-free).
    """

    def phi(self, e: float, channel: int) -> float: ...
