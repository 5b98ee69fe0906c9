"""The layout: every module's file path ends in its import path, and imports only point down.

The layer contract lives in pyproject.toml ([tool.importlinter]) and is checked with
import-linter on the real package. A copy of the tree with one upward import added shows
that the contract catches it. A module graph from grimp shows there is no import cycle.
"""

from __future__ import annotations

import importlib.util
import pkgutil
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

import chatterfree

ROOT = Path(__file__).resolve().parents[2]
PORTIONS = ("consensus", "transport", "runtime", "world", "agents", "recorder", "ros2", "drawing", "orchestrator", "api")


def all_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.walk_packages(chatterfree.__path__, "chatterfree."))


def test_every_module_lives_at_its_import_path():
    modules = all_modules()
    assert len(modules) > 40
    for name in modules:
        spec = importlib.util.find_spec(name)
        assert spec is not None and spec.origin is not None, name
        path = Path(spec.origin).resolve()
        tail = Path(*name.split("."))
        assert str(path).endswith(str(tail) + ".py") or str(path).endswith(str(tail / "__init__.py")), (name, path)
        assert path.is_relative_to(ROOT), f"{name} is imported from outside the checkout: {path}"


def test_pyproject_has_no_package_dir_renaming():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "package-dir" not in cfg.get("tool", {}).get("setuptools", {})
    assert "sources" not in cfg["tool"]["hatch"]["build"]["targets"]["wheel"]
    assert cfg["tool"]["hatch"]["build"]["targets"]["wheel"]["packages"] == [f"{p}/chatterfree" for p in PORTIONS]


def lint(cwd: Path, sys_path: list[str]) -> subprocess.CompletedProcess[str]:
    """import-linter on the tree at ``sys_path`` with the contract of ``cwd/pyproject.toml``."""
    code = ("import sys; sys.path[:0] = " + repr(sys_path) + "; import chatterfree; "
            "from importlinter.cli import lint_imports; sys.exit(lint_imports(no_cache=True))")
    site = sysconfig.get_paths()["purelib"]
    # -S: no .pth files, so the editable checkout does not join the copy
    return subprocess.run([sys.executable, "-S", "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": site, "PATH": "/usr/bin:/bin"})


def test_layer_contract_holds():
    res = lint(ROOT, [str(ROOT / p) for p in PORTIONS])
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    assert "1 kept, 0 broken" in res.stdout


@pytest.mark.parametrize("module, upward", [
    ("consensus/chatterfree/consensus/laws.py", "chatterfree.transport.wire"),
    ("transport/chatterfree/transport/keys.py", "chatterfree.runtime.exits"),
    ("world/chatterfree/world/lockstep.py", "chatterfree.agents.follower"),
    ("recorder/chatterfree/recorder/recorder.py", "chatterfree.drawing.figures"),
    ("drawing/chatterfree/drawing/style.py", "chatterfree.orchestrator.launch.local"),
])
def test_layer_contract_catches_an_upward_import(tmp_path, module, upward):
    for p in PORTIONS:
        shutil.copytree(ROOT / p / "chatterfree", tmp_path / p / "chatterfree", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n\ndef _upward() -> None:\n    import {upward}  # noqa: F401\n")
    res = lint(tmp_path, [str(tmp_path / p) for p in PORTIONS])
    assert res.returncode == 1, res.stdout[-2000:]
    assert "BROKEN" in res.stdout and upward in res.stdout


def test_no_import_cycles():
    import grimp

    graph = grimp.build_graph("chatterfree", cache_dir=None)
    modules = sorted(graph.modules)
    assert len(modules) > 40 and "chatterfree.consensus.laws" in modules and "chatterfree.world.lockstep" in modules
    index = {m: i for i, m in enumerate(modules)}
    edges = {m: {d for d in graph.find_modules_directly_imported_by(m) if d in index} for m in modules}
    # Tarjan's strongly connected components
    counter = [0]
    low: dict[str, int] = {}
    num: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        num[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in num:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], num[w])
        if low[v] == num[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for m in modules:
        if m not in num:
            visit(m)
    # a package importing its own submodules is not a cycle worth naming
    cycles = [c for c in cycles if not all(x == c[0] or x.startswith(c[0] + ".") for x in c)]
    assert cycles == [], cycles


def test_test_modules_have_unique_basenames():
    # pytest's default import mode puts each test directory on sys.path, so two test files with
    # the same basename collide at collection on a clean clone.
    names = [p.name for p in (ROOT / "tests").rglob("test_*.py")]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    assert not duplicates, f"test modules share a basename: {duplicates}"
