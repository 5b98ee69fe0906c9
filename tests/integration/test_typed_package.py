"""The installed package is typed (PEP 561): a user's mypy reads its annotations.

A wheel is built from the tree (``uv build --wheel``) and installed with its dependencies into
a virtual environment of its own; mypy runs with ``--python-executable`` of that environment
from a directory outside the checkout, so it finds ``chatterfree`` in that environment's
site-packages only, never in the source tree. A correct script passes; a script with a type
error in its use of ``chatterfree.run`` and ``chatterfree.load`` is caught, which only happens
when mypy uses the package's annotations (without ``py.typed`` it refuses the package with
"module is installed, but missing library stubs or py.typed marker").

Needs the project's uv (``make install`` bootstraps it into .uv/); the installation takes the
locked versions (``uv export --frozen``) from uv's cache where it has them, else from PyPI.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
UV = REPO / ".uv" / "bin" / "uv"

GOOD = textwrap.dedent("""
    import chatterfree
    from chatterfree import Result, Scenario

    sc: Scenario = chatterfree.load("paper")
    ticks: int = sc.ticks
    result: Result = chatterfree.run(sc.with_changes({"duration": 0.05}), engine="inproc")
    code: int | None = result.exit_code
    error: object = result.summary["final_formation_error"]
    print(ticks, code, error, result.trace.ticks)
""")

BAD = textwrap.dedent("""
    import chatterfree

    name: int = chatterfree.load("paper").name
    chatterfree.run("paper", engine=3)
""")


def _uv(*args: str, cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "UV_PYTHON_DOWNLOADS": "never"}
    env.pop("VIRTUAL_ENV", None)
    return subprocess.run([str(UV), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The python of a fresh venv holding the wheel built from this tree, and mypy."""
    if not UV.is_file():
        pytest.skip(f"no {UV} (make install bootstraps it)")
    work = tmp_path_factory.mktemp("typed")
    built = _uv("build", "--wheel", "--out-dir", str(work / "dist"), str(REPO), cwd=REPO, timeout=600)
    assert built.returncode == 0, built.stderr[-3000:]
    wheel = next((work / "dist").glob("chatterfree-*.whl"))
    with zipfile.ZipFile(wheel) as z:
        assert "chatterfree/py.typed" in z.namelist(), "the wheel has no py.typed marker"
    # the locked versions of the runtime dependencies (no extras, not the project itself), and mypy
    req = _uv("export", "--frozen", "--no-dev", "--no-hashes", "--no-emit-project", "--no-annotate", "--no-header",
              "--output-file", str(work / "locked.txt"), cwd=REPO, timeout=120)
    assert req.returncode == 0, req.stderr[-3000:]
    mypy_pin = next(line for line in (REPO / "uv.lock").read_text().split("[[package]]") if '\nname = "mypy"\n' in line)
    mypy_version = mypy_pin.split('version = "', 1)[1].split('"', 1)[0]
    venv = work / "venv"
    made = _uv("venv", "--quiet", "--python", sys.executable, str(venv), cwd=work, timeout=120)
    assert made.returncode == 0, made.stderr
    python = venv / "bin" / "python"
    inst = _uv("pip", "install", "--quiet", "--python", str(python), "-r", str(work / "locked.txt"), str(wheel),
               f"mypy=={mypy_version}", cwd=work, timeout=900)
    assert inst.returncode == 0, inst.stderr[-3000:]
    return python


def _mypy(python: Path, script: str, where: Path) -> subprocess.CompletedProcess[str]:
    (where / "user.py").write_text(script)
    # mypy of that venv, on a script outside the checkout, with no config of ours in reach; the
    # cache (of the installed package's modules) is shared by the tests of this module
    cache = python.parents[2] / "mypy-cache"
    return subprocess.run([str(python), "-m", "mypy", "--strict", "--cache-dir", str(cache), "--python-executable", str(python),
                           "user.py"], cwd=where, capture_output=True, text=True, timeout=600)


def test_the_installed_package_is_what_mypy_finds(installed, tmp_path):
    probe = subprocess.run([str(installed), "-c", "import chatterfree, pathlib; print(pathlib.Path(chatterfree.__path__[0]).resolve())"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert probe.returncode == 0, probe.stderr
    where = Path(probe.stdout.strip())
    assert not where.is_relative_to(REPO) and (where / "py.typed").is_file(), where


def test_a_user_script_type_checks_against_the_installed_package(installed, tmp_path):
    res = _mypy(installed, GOOD, tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Success: no issues found in 1 source file" in res.stdout
    ran = subprocess.run([str(installed), "user.py"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert ran.returncode == 0 and ran.stdout.split()[:2] == ["6000", "0"], ran.stdout + ran.stderr


def test_a_wrong_use_of_the_api_is_caught(installed, tmp_path):
    res = _mypy(installed, BAD, tmp_path)
    assert res.returncode == 1, res.stdout + res.stderr
    assert 'user.py:4: error: Incompatible types in assignment (expression has type "str", variable has type "int")' in res.stdout
    assert 'user.py:5: error: Argument "engine" to "run" has incompatible type "int"; expected "str"' in res.stdout
    assert "py.typed" not in res.stdout
