"""The live Foxglove server (``run --foxglove PORT``) with the protocol's own client library.

``tests/foxglove-client/client.mjs`` drives ``@foxglove/ws-protocol`` 0.8.0 (npm, over the
``ws`` package) with node: it subscribes to every advertised channel and counts messages.
foxglove-sdk's server accepts the subprotocol ``foxglove.sdk.v1`` only (its handshake answers
HTTP 400 to anything else); ``FoxgloveClient.SUPPORTED_SUBPROTOCOL``, the library's default,
is ``foxglove.websocket.v1``. So a client must offer ``foxglove.sdk.v1`` (docs/deployment.md,
"Which Foxglove clients connect"); the test also pins the refusal, so that the docs are
revisited when an SDK release serves both.

Needs node (>= 18) and npm; the client's packages are installed with ``npm ci`` from the
committed lock. Skipped, with the reason, where node or the packages are missing.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from chatterfree.drawing.foxglove import channel_schemas
from chatterfree.transport.session import free_tcp_endpoint

pytestmark = pytest.mark.integration

CLIENT = Path(__file__).resolve().parents[1] / "foxglove-client"


@pytest.fixture(scope="module")
def node() -> str:
    exe = shutil.which("node")
    if exe is None:
        pytest.skip("node is not installed (Debian: apt-get install nodejs npm)")
    version = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=30).stdout.strip()
    if int(version.lstrip("v").split(".")[0]) < 18:
        pytest.skip(f"node {version} is older than 18")
    if not (CLIENT / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        npm = shutil.which("npm")
        if npm is None:
            pytest.skip("npm is not installed: cannot install @foxglove/ws-protocol (Debian: apt-get install npm)")
        res = subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=CLIENT, capture_output=True, text=True, timeout=600)
        if res.returncode != 0:
            pytest.skip(f"npm ci in {CLIENT} failed: {(res.stderr.strip().splitlines() or ['?'])[-1]}")
    return exe


def _client(node: str, port: int, subprotocol: str, deadline_s: float) -> subprocess.Popen[str]:
    """The node client, started at once: it waits for the server (until its deadline) by itself."""
    return subprocess.Popen([node, "client.mjs", f"ws://127.0.0.1:{port}", subprotocol, str(len(channel_schemas())), str(deadline_s)],
                            cwd=CLIENT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)


def _result(proc: subprocess.Popen[str], timeout: float) -> tuple[int, dict]:
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    lines = out.strip().splitlines()
    assert lines, err[-2000:]
    return proc.returncode, json.loads(lines[-1])


def test_the_npm_client_receives_every_channel_of_a_live_run(node, short_scenario, cosim):
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    # both clients start with the run (node starts slowly) and connect as soon as the server listens
    clients = [_client(node, port, "default", deadline_s=180.0), _client(node, port, "foxglove.sdk.v1", deadline_s=180.0)]
    run = cosim(short_scenario(duration=60.0), name="fox", deadline=30.0, extra=("--foxglove", str(port), "--startup-timeout", "90"))
    try:
        (code_default, refused), (code, got) = (_result(c, 240.0) for c in clients)
    finally:
        for c in clients:
            if c.poll() is None:
                c.kill()
                c.wait(30)
    # the library's default subprotocol is refused by foxglove-sdk's handshake
    assert code_default == 1 and refused == {"offered": "foxglove.websocket.v1", "error": "HTTP 400 for subprotocol foxglove.websocket.v1"}
    assert code == 0, got
    assert got["subprotocol"] == "foxglove.sdk.v1" and "chatterfree" in got["serverInfo"]["name"]
    assert got["channels"] == {topic: name for topic, _enc, name, _se, _d in channel_schemas()}
    assert all(n > 0 for n in got["messages"].values()), got["messages"]
    assert run.wait(300) == 0, run.stderr
