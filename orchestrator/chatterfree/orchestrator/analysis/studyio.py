"""What the study commands (``chatterfree compare``, ``chatterfree delays``) share: their option
values, each refused in one line (exit 2), and their results as strict JSON."""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from chatterfree.runtime.exits import UsageError


def positive(text: Any, what: str) -> float:
    """``text`` as a finite number > 0; UsageError naming ``what`` otherwise."""
    try:
        val = float(text)
    except (TypeError, ValueError):
        raise UsageError(f"{what}: expected a number > 0, got {text!r}") from None
    if not math.isfinite(val) or val <= 0:
        raise UsageError(f"{what}: expected a number > 0, got {text!r}")
    return val


def jobs(text: Any) -> int:
    """``--jobs``: a positive integer, default the CPU count."""
    if text is None:
        return max(1, os.cpu_count() or 1)
    try:
        val = int(str(text))
    except ValueError:
        raise UsageError(f"--jobs: expected a positive integer, got {text!r}") from None
    if val < 1:
        raise UsageError(f"--jobs: expected a positive integer, got {text!r}")
    return val


def json_safe(x: Any) -> Any:
    """``x`` with every non-finite float as None and numpy scalars as Python numbers (strict JSON)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return json_safe(x.item())
    return x
