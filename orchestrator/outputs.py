"""Where a run's files go, and writing them: summary.json and figures."""

from __future__ import annotations

import json
import os
from pathlib import Path

from .errors import UsageError


def prepare_out_dir(path: str | os.PathLike) -> Path:
    """Create the output directory or refuse it with a one-line reason."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create directory ({exc.strerror})") from None
    if not out.is_dir():
        raise UsageError(f"--out {out}: not a directory")
    probe = out / ".chatterfree-write-test"
    try:
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"--out {out}: directory is not writable ({exc.strerror})") from None
    return out


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def write_run_figures(sc, trace, summary: dict, out: Path) -> list[Path]:
    from .figures import plot_safety, write_figures

    bound = (summary.get("settling_bound") or {}).get("consensus")
    obstacles = [(o.center[0], o.center[1], o.radius) for o in sc.obstacles]
    safety = plot_safety(trace, obstacles=obstacles, path=out / "safety.png")
    return [safety] + write_figures(
        trace,
        sc.offsets,
        sc.edge_list,
        out,
        obstacles=[(o.center[0], o.center[1], o.radius) for o in sc.obstacles],
        settling_time=summary.get("settling_time"),
        bound_time=bound,
        tol=sc.analysis.settle_tol,
    )
