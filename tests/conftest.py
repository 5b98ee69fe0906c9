"""Fixtures shared by the tests: short scenarios and co-simulation runs that are always cleaned up."""

from __future__ import annotations

import pytest

from support.swarm import CosimRun, write_short_scenario
from support.swarm import cosim as cosim_to_end


@pytest.fixture
def short_scenario(tmp_path):
    """Factory: ``short_scenario(duration=6.0, edits={...})`` -> path of a short paper variant."""
    count = [0]

    def make(duration: float = 6.0, name: str = "paper", edits: dict[str, str] | None = None):
        count[0] += 1
        return write_short_scenario(tmp_path / f"short-{count[0]}.toml", duration=duration, name=name, edits=edits)

    return make


@pytest.fixture
def cosim(tmp_path):
    """Factory of :class:`CosimRun`; every run is killed (by pid) at teardown if still there."""
    runs: list[CosimRun] = []

    def start(scenario, name: str = "run", **kw) -> CosimRun:
        r = CosimRun(scenario, tmp_path / name, **kw)
        runs.append(r)
        return r

    yield start
    for r in runs:
        r.kill_everything()


@pytest.fixture(scope="session")
def builtin_run(tmp_path_factory):
    """Factory: ``builtin_run(name)`` -> (exit code, summary, out dir) of the full built-in
    scenario ``name`` co-simulated to its end with its MCAP log and figures, once per session.
    The tests that share a run only read its directory; each asserts what it needs of it."""
    runs: dict[str, tuple[int, dict, object]] = {}

    def get(name: str):
        if name not in runs:
            out = tmp_path_factory.mktemp(f"builtin-{name}") / "run"
            code, summary = cosim_to_end(name, out, timeout=900)
            runs[name] = (code, summary, out)
        return runs[name]

    return get
