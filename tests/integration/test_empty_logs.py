"""Logs with no readable tick are refused; a log with some ticks gives its partial summary.

The four logs of issue 24: a real run's log cut inside its first chunk (twice: in the chunk's
header, in its compressed records), a log holding only the scenario records, and a log whose
messages are all malformed. ``summarize``, ``plot`` and ``replay --save`` each print one line,
``LOG: no tick could be read (reason)``, and exit 2, writing nothing. The same log cut after
its first chunk still has ticks: ``summarize`` gives the partial summary (completed: false),
with null, never 0.0, where a metric cannot be computed.
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import pytest

from chatterfree.consensus.scenario import load_scenario
from chatterfree.recorder.mcapfile import RunLogWriter, read_run_log
from support.swarm import run_cli, write_short_scenario

pytestmark = pytest.mark.integration

CHUNK = 0x06  # MCAP record opcodes
MAGIC = 8  # bytes of the magic at the start of the file


@pytest.fixture(scope="module")
def real_log(tmp_path_factory) -> Path:
    """run.mcap of a short co-simulation."""
    work = tmp_path_factory.mktemp("real")
    scenario = write_short_scenario(work / "short.toml", duration=3.0)
    r = run_cli(["run", str(scenario), "--out", str(work / "run"), "--no-figures", "--quiet", "--startup-timeout", "90"], timeout=600)
    assert r.returncode == 0, r.stderr
    return work / "run" / "run.mcap"


def first_chunk(data: bytes) -> tuple[int, int]:
    """(offset, record length) of the first chunk record of an MCAP file."""
    pos = MAGIC
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == CHUNK:
            return pos, length
        pos += 9 + length
    raise AssertionError("no chunk in the file")


def _writer(path: Path) -> RunLogWriter:
    sc = load_scenario("paper")
    return RunLogWriter(path, scenario_toml=sc.source, scenario_meta={}, version="test", robots=sc.n, dt=sc.dt,
                        offsets=sc.offsets, edges=sc.edge_list)


def cut_in_chunk_header(real_log: Path, tmp: Path) -> Path:
    data = real_log.read_bytes()
    at, _length = first_chunk(data)
    out = tmp / "run.mcap"
    out.write_bytes(data[:at + 9 + 12])  # the chunk's opcode and length, part of its start time
    return out


def cut_in_chunk_records(real_log: Path, tmp: Path) -> Path:
    data = real_log.read_bytes()
    at, length = first_chunk(data)
    out = tmp / "run.mcap"
    out.write_bytes(data[:at + 9 + length // 2])
    return out


def only_the_scenario(_real_log: Path, tmp: Path) -> Path:
    out = tmp / "run.mcap"
    _writer(out).close()  # header, metadata, the scenario attachment; a complete file without messages
    return out


def all_malformed(_real_log: Path, tmp: Path) -> Path:
    out = tmp / "run.mcap"
    with _writer(out) as w:
        for k, topic in enumerate(["clock", "applied", "clock", "applied", "done"]):
            w.write_wire(topic, b"\xc1not msgpack" if k % 2 else b"\x93\x01\x02\x03", k, k)
    return out


LOGS = {
    "cut-in-chunk-header": (cut_in_chunk_header, r"the file is cut short before any message of the world: .+"),
    "cut-in-chunk-records": (cut_in_chunk_records, r"the file is cut short before any message of the world: .+"),
    "only-the-scenario": (only_the_scenario, r"the log holds its scenario but no message of the world"),
    "all-malformed": (all_malformed, r"no valid clock or applied message among the 5 messages of the world; refused: "
                                     r"[a-z_]+ \d+(, [a-z_]+ \d+)*"),
}


@pytest.mark.parametrize("command", ["summarize", "plot", "replay"])
@pytest.mark.parametrize("kind", list(LOGS))
def test_a_log_with_no_tick_is_refused_in_one_line(real_log, tmp_path, kind, command):
    make, reason = LOGS[kind]
    log = make(real_log, tmp_path)
    out = tmp_path / "out"
    argv = {"summarize": ["summarize", str(log), "--out", str(out / "s.json")], "plot": ["plot", str(log), "--out", str(out)],
            "replay": ["replay", str(log), "--save", str(out / "x.rrd")]}[command]
    r = run_cli(argv, timeout=300)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stdout == ""
    assert re.fullmatch(rf"chatterfree {command}: error: {re.escape(str(log))}: no tick could be read \({reason}\)\n", r.stderr), r.stderr
    assert not out.exists()


@pytest.mark.parametrize("kind", list(LOGS))
def test_open_log_refuses_a_log_with_no_tick_with_the_same_line(real_log, tmp_path, kind):
    import chatterfree
    from chatterfree.runtime.exits import UsageError

    make, reason = LOGS[kind]
    log = make(real_log, tmp_path)
    with pytest.raises(UsageError) as err:
        chatterfree.open_log(log)
    assert re.fullmatch(rf"{re.escape(str(log))}: no tick could be read \({reason}\)", str(err.value)), str(err.value)


def test_a_log_with_some_ticks_gives_its_partial_summary(real_log, tmp_path):
    """The real log's first 120 clock, applied and event messages, as a log of a run that stopped there."""
    rl = read_run_log(real_log)
    sc = load_scenario("paper")
    part = tmp_path / "run.mcap"
    with RunLogWriter(part, scenario_toml=rl.scenario_toml or "", scenario_meta=rl.scenario_meta, version="test", robots=sc.n, dt=sc.dt,
                      offsets=sc.offsets, edges=sc.edge_list) as w:
        for topic, t_ns, payload in [m for m in rl.wire if m[0] in ("clock", "applied", "event")][:120]:
            w.write_wire(topic, payload, t_ns, t_ns)
    r = run_cli(["summarize", str(part)], timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["completed"] is False and s["end_reason"] == "no_done_message" and 50 < s["ticks"] == s["stopped_at_tick"] < 60
    # what a partial trace can give is a number; nothing is a 0.0 standing in for "unknown"
    assert s["final_formation_error"] is not None and s["tv_per_s"]["v"] is not None and s["no_slip_residual"] is not None
    assert s["missed_controls"] == {"count": 0, "runs": [], "runs_total": 0}
