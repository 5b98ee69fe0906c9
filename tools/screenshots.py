"""Regenerate the README's viewer screenshots from a real run, headless (``make screenshots``).

1. ``chatterfree run paper`` (a real co-simulation) writes run.mcap;
2. ``chatterfree replay run.mcap --save replay.rrd``, shot at t = 5 s and t = 60 s;
3. the raw run.mcap opened by Rerun's own MCAP loader (no conversion of ours), shot at t = 30 s;
4. ``chatterfree run paper --view --view-url URL`` streaming into a headless viewer, shot
   while the run goes on.

The viewer is Rerun's own binary, ``rerun --headless --renderer vulkan`` (software Vulkan, e.g.
Debian's mesa-vulkan-drivers), driven by ``rerun.Viewer``. Every wait has a
deadline; the viewers are stopped by pid.

    python tools/screenshots.py [--out docs/img] [--work runs/screenshots] [--size 1600x900]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
from rerun import Viewer

BIN = Path(sys.executable).parent
CLI = [str(BIN / "chatterfree")]
RERUN = str(BIN / "rerun")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class HeadlessViewer:
    """A headless Rerun viewer on a free port, and a client that drives it."""

    def __init__(self, size: str, log: Path) -> None:
        self.port = free_port()
        self.url = f"rerun+http://127.0.0.1:{self.port}/proxy"
        self._log = open(log, "wb")
        # one render thread and one compute thread: the software renderer must leave the CPU to a live run
        env = {**os.environ, "LP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen([RERUN, "--headless", "--renderer", "vulkan", "--window-size", size, "--port", str(self.port),
                                      "--hide-welcome-screen", "--memory-limit", "4GB", "--threads", "1"], stdout=self._log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        end = time.monotonic() + 60.0
        while True:
            try:
                self.client = Viewer.connect(self.url)
                self.client.get_state()
                return
            except Exception:
                if self.proc.poll() is not None or time.monotonic() > end:
                    self.close()
                    raise RuntimeError(f"the headless viewer did not come up (see {log})") from None
                time.sleep(0.5)

    def open(self, path: Path, timeout: float = 120.0) -> None:
        self.client.open(str(path.resolve()))
        end = time.monotonic() + timeout
        while self.client.get_state().loading and time.monotonic() < end:
            time.sleep(0.5)
        time.sleep(5.0)  # the viewer's start-up notice fades out

    def shoot(self, out: Path, timeline: str | None = None, *, duration: float | None = None, timestamp: float | None = None) -> None:
        if timeline is not None:
            if duration is not None:
                self.client.set_time(timeline, duration=duration, play_state="paused")
            elif timestamp is not None:
                self.client.set_time(timeline, timestamp=timestamp, play_state="paused")
            else:
                self.client.set_time(timeline, play_state="paused")
        time.sleep(2.0)  # let the software renderer paint the new time
        self.client.save_screenshot(str(out.resolve()))
        print(f"wrote {out}", flush=True)

    def close(self) -> None:
        """Stop the viewer: the ``rerun`` launcher and the viewer binary it started."""
        try:
            tree = [*psutil.Process(self.proc.pid).children(recursive=True), psutil.Process(self.proc.pid)]
        except psutil.NoSuchProcess:
            tree = []
        for p in tree:
            try:
                p.terminate()
            except psutil.NoSuchProcess:
                pass
        _gone, alive = psutil.wait_procs(tree, timeout=10)
        for p in alive:
            p.kill()
        psutil.wait_procs(alive, timeout=10)
        self._log.close()


def run(args: list[str], timeout: float) -> None:
    print("$ chatterfree " + " ".join(args), flush=True)
    subprocess.run(CLI + args, check=True, timeout=timeout, stdin=subprocess.DEVNULL)


def latest_sim_time(client: Viewer) -> float:
    """The newest sim time [s] the viewer holds on ``sim_time`` (0 if none yet)."""
    best = 0.0
    for rec in client.get_state().recordings:
        for tl in rec.timelines:
            if tl.name == "sim_time" and tl.end is not None:
                best = max(best, tl.end / 1e9)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/img")
    ap.add_argument("--work", default="runs/screenshots")
    ap.add_argument("--size", default="1600x900")
    a = ap.parse_args()
    out, work = Path(a.out), Path(a.work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    paper = work / "paper"
    run(["run", "paper", "--out", str(paper), "--quiet", "--no-figures"], timeout=600)
    rrd = work / "replay.rrd"
    run(["replay", str(paper / "run.mcap"), "--save", str(rrd)], timeout=600)

    viewer = HeadlessViewer(a.size, work / "viewer-replay.log")
    try:
        viewer.open(rrd)
        viewer.shoot(out / "replay-t5.png", "sim_time", duration=5.0)
        viewer.shoot(out / "replay-t60.png", "sim_time", duration=60.0)
    finally:
        viewer.close()

    viewer = HeadlessViewer(a.size, work / "viewer-mcap.log")
    try:
        viewer.open(paper / "run.mcap")
        viewer.shoot(out / "mcap-in-rerun.png", "message_log_time", timestamp=30.0)
    finally:
        viewer.close()

    viewer = HeadlessViewer(a.size, work / "viewer-live.log")
    live = None
    try:
        cmd = CLI + ["run", "paper", "--out", str(work / "live"), "--quiet", "--no-figures", "--view-url", viewer.url]
        print("$ " + " ".join(cmd[1:]), flush=True)
        live = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
        end = time.monotonic() + 300.0
        while latest_sim_time(viewer.client) < 25.0 and live.poll() is None and time.monotonic() < end:
            time.sleep(0.25)
        viewer.shoot(out / "live.png")
        code = live.wait(timeout=max(1.0, end - time.monotonic()))
        if code != 0:
            raise SystemExit(f"the live run exited with code {code} (see {work / 'live'}); its screenshot is not kept")
    finally:
        if live is not None and live.poll() is None:
            live.terminate()
            live.wait(30)
        viewer.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
