"""The rows of ``chatterfree sweep``: results.csv's columns, one row per run, and the cells read back."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from .sweepgrid import Run

RESULTS = "results.csv"
METRICS = ("completed", "final_formation_error", "settling_time", "tv_per_s_v", "tv_per_s_omega", "max_abs_v",
           "max_abs_omega", "missed_controls", "ticks", "trajectory_sha256")


def columns(keys: list[str]) -> list[str]:
    return ["run", "point", *keys, "seed", "engine", "status", *METRICS, "wall_s", "run_id", "error"]


def status_of(summary: dict[str, Any] | None) -> str:
    """failed (no summary), degraded (a co-simulation that lost controls or robots: exit 3), or ok."""
    if summary is None:
        return "failed"
    if summary.get("exit_code") == 3 or (summary.get("missed_controls") or {}).get("count"):
        return "degraded"
    return "ok"


def make_row(run: Run, engine: str, summary: dict[str, Any] | None, error: str) -> dict[str, Any]:
    row: dict[str, Any] = {"run": run.index, "point": run.point, **dict(run.params), "seed": run.seed, "engine": engine,
                           "status": status_of(summary), "run_id": run.run_id, "error": error}
    if summary is not None:
        tv = summary.get("tv_per_s") or {}
        row.update(completed=bool(summary.get("completed", True)), final_formation_error=summary.get("final_formation_error"),
                   settling_time=summary.get("settling_time"), tv_per_s_v=tv.get("v"), tv_per_s_omega=tv.get("omega"),
                   max_abs_v=summary.get("max_abs_v"), max_abs_omega=summary.get("max_abs_omega"),
                   missed_controls=(summary.get("missed_controls") or {}).get("count"), ticks=summary.get("ticks"),
                   trajectory_sha256=summary.get("trajectory_sha256"), wall_s=summary.get("wall_s"))
    return row


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def read_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)


def _num(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def _typed(cells: list[str]) -> list[Any]:
    """A results.csv column for parquet: numbers as floats, true/false as bools, else text."""
    filled = [c for c in cells if c != ""]
    if filled and all(c in ("True", "False") for c in filled):
        return [None if c == "" else c == "True" for c in cells]
    try:
        return [None if c == "" else float(c) for c in cells]
    except ValueError:
        return [None if c == "" else c for c in cells]
