"""The start-up report counts from the command and says what it waits for: the launcher
spawning, the world's router, the tokens, the leader (launch/watch.py StartupReport), and the
command's clock (progress.command_started)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from chatterfree.orchestrator.launch.plan import Service
from chatterfree.orchestrator.launch.watch import StartupReport
from chatterfree.orchestrator.progress import command_started
from chatterfree.transport import keys
from support.roles import Clock

RUN = "clock"
SERVICES = [Service("recorder", "record", 0, ()), Service("world", "world", 0, ()), Service("leader", "leader", 0, ()),
            Service("follower-1", "follower", 1, ()), Service("viewer", "viewer", 0, ())]


def test_every_stage_is_named_and_counted_from_the_command():
    now = Clock()
    said: list[str] = []
    command = now() - 2.0  # the command started 2 s before the launcher
    report = StartupReport(SERVICES, said.append, command, now=now)
    report.spawning(len(SERVICES))
    report.spawned_one()  # the world: 2 s after the command, so the first line is due at once
    assert said == ["starting: 0/4 processes ready after 2.0 s; spawning them (1/5 started)"]
    report.waiting_for_router("tcp/127.0.0.1:7447")
    now.t += 3.0
    report.tell(now())
    assert said[-1] == "starting: 0/4 processes ready after 5.0 s; waiting for the world's router on tcp/127.0.0.1:7447"
    report.spawning(len(SERVICES))
    for _ in range(4):
        report.spawned_one()  # within 3 s of the last line: quiet
    now.t += 3.0
    report.tell(now())
    assert said[-1] == "starting: 0/4 processes ready after 8.0 s; spawning them (5/5 started)"
    report.waiting_for_tokens()
    for role, rid in (("world", 0), ("leader", 0), ("record", 0)):
        report.token(RUN, keys.alive(RUN, role, rid, "a0"), True)
    now.t += 3.0
    report.tell(now())
    assert said[-1] == "starting: 3/4 processes ready after 11.0 s; waiting for follower/1"
    report.token(RUN, keys.alive(RUN, "follower", 1, "a0"), True)
    now.t += 3.0
    report.tell(now())
    assert said[-1] == "starting: 4/4 processes ready after 14.0 s; waiting for the leader's first reference"
    now.t += 0.5
    report.started()
    assert said[-1] == "all 4 processes ready after 14.5 s; running" and len(said) == 6


def test_the_command_clock_starts_with_the_process():
    code = "import time; from chatterfree.orchestrator.progress import command_started; print(time.monotonic() - command_started())"
    before = time.monotonic()
    out = subprocess.run([sys.executable, "-c", f"import time; time.sleep(0.5); {code}"], capture_output=True, text=True,
                         timeout=60, check=True)
    wall = time.monotonic() - before
    age = float(out.stdout)
    tick = 1.0 / os.sysconf("SC_CLK_TCK")  # the kernel's start time is in clock ticks, rounded down
    assert 0.5 <= age <= wall + tick  # the interpreter's start and the sleep count; nothing before the process does
    assert command_started() == command_started()  # one moment per process
