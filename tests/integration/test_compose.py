"""``chatterfree compose`` and ``chatterfree serve``: the services of the compose file, their
commands, and swarms started by hand the way compose starts them, around ``serve`` on loopback."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import psutil
import pytest

from chatterfree.orchestrator import cli
from chatterfree.orchestrator.launch.compose import compose_document, compose_text, substitute_env
from chatterfree.orchestrator.launch.plan import Service, plan
from chatterfree.orchestrator.launch.swarm import Swarm
from chatterfree.runtime import exits
from chatterfree.transport.session import free_tcp_endpoint
from support.procs import chatterfree_cmd
from support.swarm import inproc_hash, run_cli, write_short_scenario

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "compose.yaml"


def test_services_and_their_restart_policies():
    doc = compose_document("paper", out_file=str(COMPOSE))
    svcs = doc["services"]
    assert list(svcs) == ["orchestrator", "recorder", "world", "leader", "follower-1", "follower-2", "follower-3", "follower-4"]
    for name, svc in svcs.items():
        # a controller that fails is restarted and rejoins; the core processes are not
        assert svc["restart"] == ("on-failure" if name == "leader" or name.startswith("follower-") else "no"), name
        if name != "orchestrator":
            assert svc["depends_on"] == {"orchestrator": {"condition": "service_healthy"}}
    assert svcs["orchestrator"]["command"][:2] == ["serve", "paper"] and "ports" not in svcs["orchestrator"]


def test_the_committed_compose_file_is_the_generated_one():
    assert COMPOSE.read_text() == compose_text("paper", out_file=str(COMPOSE)), (
        "compose.yaml is stale: run `chatterfree compose paper -o compose.yaml`")


@pytest.mark.parametrize("env", [{}, {"CHATTERFREE_RUN": "trial_7"}])
def test_every_command_parses(env):
    doc = compose_document("paper", out_file=str(COMPOSE))
    parser = cli.build_parser()
    run = env.get("CHATTERFREE_RUN", "paper")
    for name, svc in doc["services"].items():
        argv = [substitute_env(a, env) for a in svc["command"]]
        assert not any("$" in a for a in argv), argv
        args = parser.parse_args(argv)
        assert args.run == run
        assert args.command == {"orchestrator": "serve", "recorder": "record"}.get(name, name.split("-")[0])
        if name.startswith("follower-"):
            assert args.id == int(name.split("-")[1])


def test_docker_compose_substitutes_like_we_do(tmp_path):
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is not installed (Debian: apt-get install docker-compose)")
    env = {"PATH": "/usr/bin:/bin", "CHATTERFREE_RUN": "trial_7"}
    res = subprocess.run([exe, "-f", str(COMPOSE), "config"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    ours = compose_document("paper", out_file=str(COMPOSE))
    for name, svc in ours["services"].items():
        for arg in svc["command"]:
            assert substitute_env(arg, {"CHATTERFREE_RUN": "trial_7"}) in res.stdout, (name, arg)


def test_any_robot_count_and_file_scenario(tmp_path):
    sc = write_short_scenario(tmp_path / "hexagon-short.toml", name="hexagon", duration=5.0)
    out = tmp_path / "compose.yaml"
    res = run_cli(["compose", str(sc), "-o", str(out), "--run", "hex1"], timeout=60)
    assert res.returncode == 0, res.stderr
    doc = compose_document(str(sc), out_file=str(out), run="hex1")
    assert [s for s in doc["services"] if s.startswith("follower-")] == [f"follower-{i}" for i in range(1, 7)]
    orch = doc["services"]["orchestrator"]
    assert orch["command"][1] == "/etc/chatterfree/scenarios/hexagon-short.toml"
    assert "./hexagon-short.toml:/etc/chatterfree/scenarios/hexagon-short.toml:ro" in orch["volumes"]


def test_bad_run_id_is_refused():
    res = run_cli(["compose", "paper", "--run", "no/slash"], timeout=60)
    assert res.returncode == 2 and "invalid run id" in res.stderr and "Traceback" not in res.stderr


def test_serve_listens_on_loopback_by_default():
    from chatterfree.orchestrator.launch import serve

    args = cli.build_parser().parse_args(["serve", "paper", "--run", "r"])
    assert args.listen == [] and args.connect == [] and serve.DEFAULT_LISTEN == "tcp/127.0.0.1:7447"


# ---------------------------------------------------------------------------- serve, on loopback
def services(sc: Path, tmp_path: Path, run: str) -> list[Service]:
    ep = free_tcp_endpoint()
    return plan(str(sc), 4, run=run, connect=ep, listen=ep, out=str(tmp_path / "out"), startup_timeout=60, figures=False)


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_serve_runs_a_swarm_started_elsewhere(tmp_path):
    sc = write_short_scenario(tmp_path / "paper-short.toml", duration=5.0)
    expected = inproc_hash(sc, tmp_path)
    swarm = Swarm(tmp_path)
    try:
        swarm.start(services(sc, tmp_path, "serve-t1"))
        codes = swarm.wait(180)
    finally:
        swarm.kill()
    logs = swarm.logs()
    assert set(codes.values()) == {exits.OK}, (codes, logs)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["completed"] and summary["trajectory_sha256"] == expected
    assert f"trajectory sha256 {expected}" in logs["orchestrator"]


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_a_killed_follower_restarted_like_compose_does_rejoins_and_serve_reports_degraded(tmp_path):
    """The generated services with follower 2 killed once and started again by its restart
    policy (the test plays docker's part): every service exits, the orchestrator's code is the
    run's, 3 (degraded), the robot rejoined, and nothing is left running."""
    sc = write_short_scenario(tmp_path / "paper-short.toml", duration=30.0)
    swarm = Swarm(tmp_path)
    restarts = 0
    try:
        swarm.start(services(sc, tmp_path, "compose-t2"))
        # wait until the run is well under way, then kill follower 2 like a crash would
        end = time.monotonic() + 120
        while time.monotonic() < end and "world is up" not in (tmp_path / "orchestrator.log").read_text():
            time.sleep(0.1)
        time.sleep(3.0)
        swarm["follower-2"].send_signal(signal.SIGKILL)
        end = time.monotonic() + 240
        while time.monotonic() < end:
            if swarm["follower-2"].poll() not in (None, exits.OK) and swarm["orchestrator"].poll() is None:
                restarts += 1  # restart: on-failure
                swarm.restart("follower-2")
            if not swarm.alive():
                break
            time.sleep(0.1)
        codes = swarm.wait(30)
    finally:
        swarm.kill(10)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    print(f"\ncompose-style restart: {restarts} restart(s), codes {codes}, outages {summary['outages']}")
    assert restarts >= 1
    assert codes["orchestrator"] == exits.DEGRADED
    assert summary["completed"] and [o["robot"] for o in summary["outages"]] == [2]
    assert not [p for p in psutil.process_iter(["cmdline"]) if "compose-t2" in (p.info["cmdline"] or [])]


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_abort_on_container_exit_still_reports_the_runs_code(tmp_path):
    """`docker compose up --abort-on-container-exit --exit-code-from orchestrator` (the test plays
    compose's part): when the first container exits at the end of the run, every other one gets
    SIGTERM; the orchestrator, stopped while it waits for the recorder to leave, still exits with
    the run's code, not 5."""
    sc = write_short_scenario(tmp_path / "paper-short.toml", duration=5.0)
    swarm = Swarm(tmp_path)
    try:
        swarm.start(services(sc, tmp_path, "compose-t3"))
        end = time.monotonic() + 200
        first = None
        while time.monotonic() < end and first is None:
            first = next((n for n, c in swarm.codes().items() if c is not None), None)
            time.sleep(0.02)
        assert first is not None and first != "orchestrator", first
        for p in swarm.alive():
            p.send_signal(signal.SIGTERM)
        codes = swarm.wait(30)
    finally:
        swarm.kill(10)
    log = (tmp_path / "orchestrator.log").read_text()
    print(f"\nfirst to exit: {first} ({codes[first]}); orchestrator {codes['orchestrator']}")
    assert codes[first] == exits.OK and codes["orchestrator"] == exits.OK, (codes, log[-800:])
    assert "done after" in log


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_serve_gives_up_when_no_world_comes():
    ep = free_tcp_endpoint()
    res = subprocess.run(chatterfree_cmd() + ["serve", "paper", "--run", "lonely", "--listen", ep, "--idle-timeout", "1.5"],
                         capture_output=True, text=True, timeout=90)
    assert res.returncode == exits.ABORTED, res
    assert "no world appeared for 1.5 s" in res.stdout
