"""Each role process imports what it uses and nothing else: a real ``python -X importtime -m
chatterfree <role> ...`` process, started with no router to reach (it imports its role, tries
to connect and gives up after its start-up timeout), and the list of modules it imported."""

from __future__ import annotations

import subprocess
import sys

import pytest

from support.procs import chatterfree_cmd

#: Never in a role process: the plotting, table, viewer and log libraries, the tools' modules
#: (analysis, launch, views), the drawing layer, and the other roles' modules.
TOOLS = ("matplotlib", "pandas", "pyarrow", "rerun", "foxglove", "PIL", "tqdm", "cryptography", "mcap",
         "chatterfree.orchestrator.analysis", "chatterfree.orchestrator.launch", "chatterfree.orchestrator.view",
         "chatterfree.orchestrator.inproc", "chatterfree.orchestrator.logs", "chatterfree.drawing", "chatterfree.api")
FORBIDDEN = {
    "follower": (*TOOLS, "chatterfree.world", "chatterfree.recorder", "chatterfree.agents.leader"),
    "leader": (*TOOLS, "chatterfree.world", "chatterfree.recorder", "chatterfree.agents.follower"),
    "world": (*TOOLS, "chatterfree.recorder", "chatterfree.agents"),
}
#: What each one does import (so that the list is the role's, not that of a process that failed early).
EXPECTED = {"follower": ("numpy", "zenoh", "chatterfree.agents.follower"), "leader": ("numpy", "zenoh", "chatterfree.agents.leader"),
            "world": ("numpy", "zenoh", "chatterfree.world.lockstep")}


def imported(role: str) -> list[str]:
    argv = [role, "--run", "imports", "--connect", "tcp/127.0.0.1:9", "--startup-timeout", "1"]
    if role == "follower":
        argv += ["--id", "1"]
    if role == "world":  # the world is the router; one that cannot listen gives up at once
        argv = ["world", "--run", "imports", "--listen", "tcp/127.0.0.1:9", "--startup-timeout", "1"]
    cmd = chatterfree_cmd()
    python = [sys.executable, "-X", "importtime", "-m", "chatterfree"] if cmd[0] != sys.executable else [*cmd[:1], "-X", "importtime", *cmd[1:]]
    res = subprocess.run([*python, *argv], capture_output=True, text=True, timeout=120)
    assert res.returncode in (2, 4), res.stderr[-2000:]  # it ran its role to the failed connection
    return [line.split("|")[2].strip() for line in res.stderr.splitlines() if line.startswith("import time:") and line.count("|") == 2
            and not line.endswith("| package")]


@pytest.mark.parametrize("role", sorted(FORBIDDEN))
def test_a_role_process_imports_only_what_it_uses(role):
    mods = imported(role)
    for name in EXPECTED[role]:
        assert name in mods, f"{role} did not import {name}: the process failed before its role ran"
    bad = sorted(m for m in mods if any(m == f or m.startswith(f + ".") for f in FORBIDDEN[role]))
    assert bad == [], f"the {role} process imports {bad}"
