"""sweep.png: each metric of a sweep against the swept parameter(s)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from .sweepgrid import Sweep
from .sweepresults import _cell, _num

LOG_CAP = 1e6  # log panels draw larger values (diverged runs) at this level, marked
PLOTTED = (("converged", "convergence rate (settled)", False), ("settling_time", "settling time [s]", False),
           ("final_formation_error", "final formation error [m]", True), ("tv_per_s_v", "TV/s of v", True))


def plot_sweep(rows: list[dict[str, str]], sweeps: list[Sweep], path: Path, title: str) -> None:
    """Each metric against the swept parameter(s): median and 10-90 % band across the runs
    of a point; lines per value of a second parameter with few values, else a heat map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    dims = [s for s in sweeps if len(s.values) > 1]
    ok = [r for r in rows if r.get("status") in ("ok", "degraded")]  # a degraded co-simulation is a measurement too

    def label(v: Any) -> str:
        return _cell(v) if not isinstance(v, float) else f"{v:g}"

    def metric(r: dict[str, str], name: str) -> float:
        if name == "converged":
            return 1.0 if r.get("settling_time") not in (None, "") else 0.0
        return _num(r.get(name))

    def groups(key_dims: list[Sweep]) -> dict[tuple[str, ...], list[dict[str, str]]]:
        out: dict[tuple[str, ...], list[dict[str, str]]] = {}
        for r in ok:
            out.setdefault(tuple(r.get(d.key, "") for d in key_dims), []).append(r)
        return out

    def numeric(s: Sweep) -> bool:
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in s.values)

    fig, axes = plt.subplots(1, len(PLOTTED), figsize=(4.2 * len(PLOTTED), 3.6), squeeze=False)
    if len(dims) >= 2 and numeric(dims[0]) and numeric(dims[1]) and len(dims[1].values) > 4:
        hx, yd = dims[0], dims[1]
        g = groups([hx, yd])
        for ax, (name, text, log) in zip(axes[0], PLOTTED):
            grid = np.full((len(yd.values), len(hx.values)), np.nan)
            for i, yv in enumerate(yd.values):
                for j, xv in enumerate(hx.values):
                    vals = [metric(r, name) for r in g.get((_cell(xv), _cell(yv)), [])]
                    vals = [v for v in vals if not math.isnan(v)]
                    if vals:
                        grid[i, j] = np.median(vals)
            shown = np.log10(grid) if log else grid
            im = ax.imshow(shown, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(hx.values)), [label(v) for v in hx.values], rotation=45, fontsize=7)
            ax.set_yticks(range(len(yd.values)), [label(v) for v in yd.values], fontsize=7)
            ax.set_xlabel(hx.key)
            ax.set_ylabel(yd.key)
            ax.set_title(("log10 " if log else "") + "median " + text, fontsize=9)
            fig.colorbar(im, ax=ax)
    else:
        xd: Sweep | None = dims[0] if dims else None
        series_dim: Sweep | None = dims[1] if len(dims) >= 2 else None
        if xd is not None and series_dim is not None and len(xd.values) <= 4 < len(series_dim.values):
            xd, series_dim = series_dim, xd
        xs: list[Any] = list(xd.values) if xd else [None]
        pos = [float(v) for v in xs] if xd and numeric(xd) else [float(i) for i in range(len(xs))]
        series = list(series_dim.values) if series_dim else [None]
        for ax, (name, text, log) in zip(axes[0], PLOTTED):
            capped = False
            for sv in series:
                med, lo, hi, px = [], [], [], []
                for xv, p in zip(xs, pos):
                    vals = [metric(r, name) for r in ok
                            if (xd is None or r.get(xd.key) == _cell(xv)) and (series_dim is None or r.get(series_dim.key) == _cell(sv))]
                    vals = [v for v in vals if not math.isnan(v)]
                    if vals:
                        px.append(p)
                        med.append(float(np.median(vals)))
                        lo.append(float(np.percentile(vals, 10)))
                        hi.append(float(np.percentile(vals, 90)))
                tag = None if series_dim is None else f"{series_dim.key} = {label(sv)}"
                over = [p for p, m in zip(px, med) if log and m > LOG_CAP]
                if log:
                    med, lo, hi = ([min(v, LOG_CAP) for v in vs] for vs in (med, lo, hi))
                line = ax.plot(px, med, "o-", ms=3, label=tag)[0]
                if over:
                    ax.plot(over, [LOG_CAP] * len(over), "^", ms=8, color=line.get_color())
                    capped = True
                if name != "converged":
                    ax.fill_between(px, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
            if xd is not None and not numeric(xd):
                ax.set_xticks(pos, [label(v) for v in xs], rotation=30, fontsize=7)
            elif xd is not None and min(pos) > 0 and max(pos) >= 20 * min(pos):
                ax.set_xscale("log")  # a parameter over decades (dt, gains)
            ax.set_xlabel(xd.key if xd else "")
            ax.set_title(text + (f" (^: > {LOG_CAP:g}, diverged)" if capped else ""), fontsize=9)
            if log:
                ax.set_yscale("log")
            if name == "converged":
                ax.set_ylim(-0.05, 1.05)
            ax.grid(alpha=0.3)
            if series_dim is not None and name == "converged":
                ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
