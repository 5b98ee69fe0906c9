"""Link drops injected into a running swarm, and what the MCAP log of a real run holds."""

from __future__ import annotations

import json
import subprocess

import pytest
from mcap.reader import make_reader

from chatterfree.orchestrator.observe import Observer
from chatterfree.transport import wire
from support.swarm import run_cli, start_run

pytestmark = pytest.mark.integration


def _wait_for_tick(endpoint: str, run_id: str, k_min: int, timeout: float = 60.0) -> int:
    with Observer(endpoint, run_id, open_timeout=60.0) as obs:
        return obs.wait_tick(k_min, timeout)


def test_isolate_robot_3_by_command_then_recover(tmp_path):
    out = tmp_path / "out"
    run = start_run("paper", out, "--no-figures")
    run_id, endpoint = run.run_id, run.listen
    try:
        k_now = _wait_for_tick(endpoint, run_id, 300)  # t = 3 s: still converging
        r = run_cli(["inject", "--run", run_id, "--connect", endpoint, "isolate", "3", "--for", "5"], timeout=60)
        assert r.returncode == 0, r.stderr
        bad = run_cli(["inject", "--run", run_id, "--connect", endpoint, "drop", "1-3", "--for", "5"], timeout=60)
        assert bad.returncode == 0  # sent; 1-3 is no edge of the ring: the world refuses it and the run goes on
        huge = run_cli(["inject", "--run", run_id, "--connect", endpoint, "drop", "2-3", "--for", "1e300"], timeout=60)
        assert huge.returncode == 0  # lasts to the end of the run; the world never dies on a command
        neg = run_cli(["inject", "--run", run_id, "--connect", endpoint, "isolate", "3", "--for", "-1"], timeout=60)
        assert neg.returncode == 2 and "--for" in neg.stderr
        code = run.finish(300).exit_code
    finally:
        run.kill()
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] and s["end_reason"] == "completed" and s["final_formation_error"] < 0.05  # 2-3 cut to the end: still a path
    changes = s["topology_changes"]
    cut = [c for c in changes if c["tick"] > k_now and all(3 not in e for e in c["edges"])]
    assert cut, changes
    start = cut[0]["tick"]
    back = [c for c in changes if c["tick"] > start]
    assert back and back[0]["tick"] - start == 500  # 5 s at dt = 0.01
    assert any(u["robot"] == 3 and u["from_tick"] == start and u["to_tick"] == start + 500 for u in s["unreachable"])
    # Cut off, robot 3 runs open loop on the broadcast u0: its consensus error freezes instead
    # of decaying, so it ends the outage far above the same robot in an undisturbed run,
    # and recovers once its links are back.
    from chatterfree.consensus.engine import run_inproc
    from chatterfree.consensus.metrics import formation_errors
    from chatterfree.recorder.runlog import load_run

    run = load_run(out / "run.mcap")
    sc, trace = run.scenario, run.trace
    err = formation_errors(trace.poses, trace.leader, sc.offsets)
    clean = run_inproc(sc)
    err_clean = formation_errors(clean.poses, clean.leader, sc.offsets)
    end = start + 499
    assert err[end, 2] > 1.5 * err_clean[end, 2]  # measured: 1.01 m against 0.49 m
    events = [wire.decode(p, wire.Event) for topic, _t, p in run.log.wire if topic == "event"]
    assert any(e.type == "inject" and e.detail.get("robot") == 3 and e.detail["from_tick"] == start for e in events)
    assert any(e.type == "inject_refused" for e in events)


def test_run_log_holds_every_tick(builtin_run, tmp_path):
    code, s, out = builtin_run("paper-switching")
    assert code == 0
    n, ticks = 4, s["ticks"]
    counts: dict[str, int] = {}
    logs = []
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for _schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/events":
                logs.append(message.data)
        attachments = [a.name for a in reader.iter_attachments()]
    # the world's per-tick messages only: every tick's clock and applied, one done, one report per process
    assert counts["applied"] == ticks and counts["clock"] == ticks and counts["done"] == 1
    assert sorted(k for k in counts if k.startswith("report/")) == sorted(
        ["report/world/0", "report/leader/0", "report/record/0"] + [f"report/follower/{i}" for i in range(1, n + 1)])
    assert not any(k.startswith(("state/", "control/")) for k in counts)
    assert meta["scenario"]["name"] == "paper-switching"
    assert "scenario.toml" in attachments
    topo = [c for c in s["topology_changes"]]
    assert len(topo) == 12 and len(logs) >= 12  # one foxglove.Log per topology change (and more events)
    rrd = tmp_path / "x.rrd"
    r = run_cli(["replay", str(out / "run.mcap"), "--save", str(rrd)], timeout=120)
    assert r.returncode == 0, r.stderr
    import os
    import sys

    rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
    v = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stderr
