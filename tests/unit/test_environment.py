"""The locked environment: uv.lock agrees with pyproject.toml, and every lower bound is a locked version.

`make test` and CI install exactly uv.lock; pyproject.toml keeps open ranges for users. A
range whose lower bound is not a version the suite runs against would promise what nobody
checked, so each lower bound must be the locked version of that package.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def uv() -> str:
    """The uv that `make` bootstrapped (.uv/bin/uv), else one on PATH."""
    local = ROOT / ".uv" / "bin" / "uv"
    found = str(local) if local.is_file() else shutil.which("uv")
    if found is None:
        pytest.skip("uv is not installed (make install bootstraps it into .uv/)")
    return found


def test_the_lock_agrees_with_pyproject():
    res = subprocess.run([uv(), "lock", "--check", "--offline"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         env={"PATH": "/usr/bin:/bin", "UV_PYTHON_DOWNLOADS": "never", "HOME": str(Path.home())})
    assert res.returncode == 0, (res.stdout + res.stderr)[-2000:] + "\nrun `make lock` after changing pyproject.toml"


def _requirements(project: dict[str, object]) -> list[str]:
    reqs = list(project["dependencies"])  # type: ignore[call-overload]
    for extra in project["optional-dependencies"].values():  # type: ignore[attr-defined]
        reqs += extra
    return reqs


def test_every_lower_bound_is_a_locked_version():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    locked: dict[str, set[str]] = {}
    for pkg in tomllib.loads((ROOT / "uv.lock").read_text())["package"]:
        locked.setdefault(pkg["name"], set()).add(pkg["version"])
    checked = 0
    for req in _requirements(project):
        m = re.fullmatch(r"([A-Za-z0-9_.-]+)(\[[^\]]*\])?\s*(.*)", req)
        assert m is not None, req
        name, spec = m.group(1).lower().replace("_", "-"), m.group(3)
        if name == "chatterfree":
            continue  # the test extra names the others
        lower = re.search(r">=\s*([0-9][0-9a-z.]*)", spec)
        assert lower is not None, f"{req}: give a lower bound (the locked version)"
        assert lower.group(1) in locked.get(name, set()), (
            f"{req}: the lower bound {lower.group(1)} is not a version the suite runs against (uv.lock has "
            f"{sorted(locked.get(name, set()))})")
        checked += 1
    assert checked >= 20


def test_the_bootstrapped_uv_is_the_pinned_one():
    """The Makefile installs the uv of [tool.uv] required-version (uv itself refuses any other)."""
    required = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["uv"]["required-version"]
    assert re.fullmatch(r"==\d+\.\d+\.\d+", required), required
    out = subprocess.run([uv(), "--version"], capture_output=True, text=True, timeout=30).stdout
    assert out.split()[1] == required.lstrip("="), out
