"""The Dockerfile builds where no container registry can be reached, and the image runs a scenario.

Needs podman and a base image already present locally (no pull is ever attempted:
``--pull=never``). The base is ``CHATTERFREE_BASE_IMAGE`` (default
``localhost/debian-python:bookworm``, built with mmdebstrap as docs/deployment.md shows). The
build itself fetches the Python dependencies from PyPI (``--network host``). Skipped, with the
reason, where either is missing.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from support.swarm import inproc

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
BASE = os.environ.get("CHATTERFREE_BASE_IMAGE", "localhost/debian-python:bookworm")
IMAGE = "localhost/chatterfree:test"
# runc here cannot raise the rlimits podman asks for by default ("error setting rlimit")
RUN_FLAGS = ["--ulimit", "nofile=4096:4096", "--ulimit", "nproc=4096:4096"]


def _why_not() -> str | None:
    if shutil.which("podman") is None:
        return "podman is not installed (Debian: apt-get install podman buildah)"
    res = subprocess.run(["podman", "image", "exists", BASE], capture_output=True, timeout=60)
    if res.returncode != 0:
        return f"no local base image {BASE} (build one with mmdebstrap, see docs/deployment.md, or set CHATTERFREE_BASE_IMAGE)"
    return None


@pytest.mark.timeout(1500)
def test_image_builds_from_a_local_base_and_runs_paper_inproc(tmp_path):
    reason = _why_not()
    if reason is not None:
        pytest.skip(reason)
    before = _dangling()
    try:
        _build_and_run(tmp_path)
    finally:  # leave no image behind: the test's own, and the stages this build left untagged
        subprocess.run(["podman", "rmi", "-f", IMAGE], capture_output=True, timeout=120)
        new = sorted(_dangling() - before)
        if new:
            subprocess.run(["podman", "rmi", "-f", *new], capture_output=True, timeout=300)


def _dangling() -> set[str]:
    res = subprocess.run(["podman", "images", "--filter", "dangling=true", "--quiet", "--no-trunc"], capture_output=True,
                         text=True, timeout=60)
    return set(res.stdout.split())


def _build_and_run(tmp_path: Path) -> None:
    build = subprocess.run(["podman", "build", "--pull=never", "--network", "host", "--build-arg", f"BASE={BASE}",
                            "-t", IMAGE, str(REPO)], capture_output=True, text=True, timeout=1200)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    # the run stage holds the installed project only: no source tree, no pip or build backend in its environment
    probe = subprocess.run(["podman", "run", "--rm", *RUN_FLAGS, "--entrypoint", "sh", IMAGE, "-c",
                            "ls /opt/chatterfree/bin; ls /src 2>&1; id -u; python -c 'import pytest' 2>&1 | tail -1; "
                            "python -c 'import hatchling' 2>&1 | tail -1"],
                           capture_output=True, text=True, timeout=120)
    assert probe.returncode == 0, probe.stderr
    listing = probe.stdout.split()
    assert "chatterfree" in listing and "pip" not in listing and "10001" in listing
    assert "No such file or directory" in probe.stdout and probe.stdout.count("ModuleNotFoundError") == 2
    out = tmp_path / "out"
    out.mkdir()
    out.chmod(0o777)  # the image's user (uid 10001) writes here
    res = subprocess.run(["podman", "run", "--rm", *RUN_FLAGS, "--network", "host", "-v", f"{out}:/out", IMAGE,
                          "run", "paper", "--engine", "inproc", "--out", "/out", "--no-figures", "--quiet"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    got = json.loads((out / "summary.json").read_text())
    reference = inproc("paper", tmp_path / "host")["trajectory_sha256"]
    assert got["engine"] == "inproc" and got["trajectory_sha256"] == reference
    # every role in the image: the co-simulation starts the router, world, leader, followers and
    # recorder as processes of their own, and the recorder draws the figures
    res = subprocess.run(["podman", "run", "--rm", *RUN_FLAGS, "--network", "host", "-v", f"{out}:/out", IMAGE,
                          "run", "paper", "--out", "/out/cosim", "--quiet", "--startup-timeout", "120"],
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    cosim = json.loads((out / "cosim" / "summary.json").read_text())
    assert cosim["completed"] and cosim["trajectory_sha256"] == reference
    assert {p["role"] for p in cosim["processes"]} == {"world", "leader", "follower", "record"}
    assert all(p["exit_code"] == 0 for p in cosim["processes"]) and (out / "cosim" / "formation.png").is_file()
    # the viewer is left out of the image: one line, exit 2
    res = subprocess.run(["podman", "run", "--rm", *RUN_FLAGS, "-v", f"{out}:/out", IMAGE, "replay", "/out/cosim/run.mcap",
                          "--save", "/out/x.rrd"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [
        "chatterfree replay: error: this needs rerun-sdk, which is not installed here (the container image leaves it out): "
        "pip install rerun-sdk"], res.stderr
