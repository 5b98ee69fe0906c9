"""Bad and oversized input: every case is refused in one line with exit 2 (or 4 for a full
disk), without a traceback, without running anything, and without growing memory."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from chatterfree.consensus.scenario import load_scenario
from chatterfree.recorder.runlog import load_run
from chatterfree.runtime import exits
from support.procs import chatterfree_cmd
from support.swarm import wide_scenario

pytestmark = pytest.mark.integration

MAX_RSS_MB = 500


TIME = shutil.which("time") or ("/usr/bin/time" if os.path.exists("/usr/bin/time") else None)


def run_measured(argv: list[str], timeout: float = 120) -> tuple[int, str, str, float]:
    """(exit code, stdout, stderr, peak resident memory in MB, 0 where GNU time is missing) of one CLI process."""
    import tempfile

    with tempfile.NamedTemporaryFile("r", suffix=".rss") as rss:
        prefix = [TIME, "-o", rss.name, "-f", "%M"] if TIME else []
        proc = subprocess.run(prefix + chatterfree_cmd() + argv, capture_output=True, text=True, timeout=timeout)
        text = rss.read().strip().splitlines()
    peak = float(text[-1]) / 1024 if text and text[-1].isdigit() else 0.0
    return proc.returncode, proc.stdout, proc.stderr, peak


def one_line_refusal(code: int, err: str, expected: int = exits.BAD_INPUT) -> None:
    assert code == expected, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def paper_with(tmp_path: Path, name: str, **changes: str) -> Path:
    text = load_scenario("paper").source
    for key, value in changes.items():
        text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value}", text)
        assert n == 1, key
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_ten_thousand_robots(tmp_path):
    path = wide_scenario(tmp_path / "many.toml", 10_000, name="many")
    code, _out, err, peak = run_measured(["run", str(path), "--out", str(tmp_path / "o")])
    one_line_refusal(code, err)
    assert "robots: expected at most 4096 robots" in err and peak < MAX_RSS_MB
    assert not (tmp_path / "o").exists()


def test_a_swarm_larger_than_the_memory_is_refused_before_anything_starts(tmp_path):
    path = wide_scenario(tmp_path / "wide.toml", 4000)
    code, _out, err, _peak = run_measured(["run", str(path), "--out", str(tmp_path / "o"), "--max-robots", "100"])
    one_line_refusal(code, err)
    assert "4000 robots need 4004 processes" in err and "--max-robots" in err


def test_a_fifty_megabyte_scenario(tmp_path):
    path = tmp_path / "fifty.toml"
    with open(path, "w") as f:
        f.write('description = "')
        f.write("a" * 50_000_000)
        f.write('"\n')
    code, _out, err, peak = run_measured(["run", str(path)])
    one_line_refusal(code, err)
    assert "a scenario is at most" in err and peak < MAX_RSS_MB


def test_a_nanosecond_tick(tmp_path):
    path = paper_with(tmp_path, "tiny-dt", dt="1e-9", duration="0.01")
    code, _out, err, peak = run_measured(["run", str(path), "--engine", "inproc"])
    one_line_refusal(code, err)
    assert "duration: expected at most" in err and peak < MAX_RSS_MB


@pytest.mark.parametrize("key", ["dt", "duration"])
def test_huge_values(tmp_path, key):
    path = paper_with(tmp_path, f"huge-{key}", **{key: "1e300"})
    code, _out, err, _peak = run_measured(["run", str(path), "--engine", "inproc"])
    one_line_refusal(code, err)
    assert f"{key}: expected" in err


def test_huge_value_in_a_table(tmp_path):
    text = load_scenario("paper").source.replace("radius = 12.0", "radius = 1e300")
    path = tmp_path / "huge-radius.toml"
    path.write_text(text)
    code, _out, err, _peak = run_measured(["show", str(path)])
    one_line_refusal(code, err)
    assert "leader.radius: expected a finite number of magnitude at most" in err


@pytest.mark.parametrize("args, what", [
    (["isolate", "99999999999999999999", "--for", "1"], "robot id"),
    (["drop", "1-1", "--for", "1"], "two different robot ids"),
    (["drop-leader", "2", "--for", "inf"], "--for"),
    (["isolate", "2", "--for", "-3"], "--for"),
])
def test_inject_refuses_bad_commands_before_connecting(args, what):
    code, _out, err, _peak = run_measured(["inject", "--run", "nosuch", "--connect", "tcp/127.0.0.1:9", *args], timeout=60)
    one_line_refusal(code, err)
    assert what in err


def test_a_full_disk_ends_the_run_in_one_line_with_the_log_closed_as_far_as_it_fits(tmp_path):
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root and mount(8)")
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        code, _out, err, _peak = run_measured(["run", "paper", "--out", str(mnt / "run"), "--no-figures", "--quiet"], timeout=300)
        one_line_refusal(code, err, exits.ABORTED)
        assert "No space left on device" in err
        run = load_run(mnt / "run" / "run.mcap")  # everything that fitted is readable
        assert run.log.recovered and run.trace.ticks > 0
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_an_unwritable_out_directory(tmp_path):
    code, _out, err, _peak = run_measured(["run", "paper", "--out", "/proc/chatterfree-cannot-write"])
    one_line_refusal(code, err)
    assert "--out" in err


def test_a_truncated_log_is_refused_by_summarize_and_plot(tmp_path):
    """summarize and plot on a log cut before its first chunk: no tick, refused in one line (exit 2)."""
    out = tmp_path / "r"
    code, _o, err, _p = run_measured(["run", paper_with(tmp_path, "p3", duration="3.0").as_posix(), "--out", str(out),
                                      "--no-figures", "--quiet"], timeout=300)
    assert code == exits.OK, err
    log = (out / "run.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log[:4096])
    code, sout, err, _p = run_measured(["summarize", str(cut)])
    one_line_refusal(code, err)
    assert sout == "" and f"{cut}: no tick could be read (" in err
    code, _o, err, _p = run_measured(["plot", str(cut), "--out", str(tmp_path / "figs")])
    one_line_refusal(code, err)
    assert not (tmp_path / "figs").exists()
