"""What the recorder draws once a run is over: the viewer channels of run.mcap and the figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from chatterfree.consensus.metrics import formation_errors
from chatterfree.consensus.scenario import Scenario
from chatterfree.consensus.trace import Trace
from chatterfree.recorder.mcapfile import RunLogWriter
from chatterfree.recorder.recorder import RunOutputs

__all__ = ["recorder_outputs", "write_log_viewer_channels"]

SCENE_PERIOD_S = 0.02  # the scene channels are written at most every 20 ms of sim time


def write_log_viewer_channels(log: RunLogWriter, sc: Scenario, trace: Trace) -> None:
    """The Foxglove scene and metric channels of the whole run, into its open log."""
    from .foxglove import write_viewer_channels

    err = formation_errors(trace.poses, trace.leader, sc.offsets)
    obstacles = np.asarray([(o.center[0], o.center[1], o.radius) for o in sc.obstacles]).reshape(-1, 3)
    write_viewer_channels(log, trace, sc.offsets, sc.edge_list, obstacles, err, every=max(1, int(round(SCENE_PERIOD_S / sc.dt))))


def _write_figures(sc: Scenario, trace: Trace, summary: dict[str, object], out: Path) -> object:
    from .figures import write_run_figures  # matplotlib only once a run is over

    return write_run_figures(sc, trace, summary, out)


def recorder_outputs() -> RunOutputs:
    """The recorder's end-of-run drawing: viewer channels into run.mcap, and the figures."""
    return RunOutputs(log_channels=write_log_viewer_channels, files=_write_figures)
