"""The run config of a swarm as large as the scenario limits admit is served and decoded: its
TOML may be as long as the scenario reader takes (a 512-robot ring is about 100 KB)."""

from __future__ import annotations

import pytest

from chatterfree.consensus.scenario import parse_scenario
from chatterfree.consensus.scenarioparts import MAX_TEXT_BYTES
from chatterfree.orchestrator.analysis.benchcosim import ring_scenario_toml
from chatterfree.runtime.process import encode_run_config
from chatterfree.transport import wire


def test_a_512_robot_run_config_round_trips():
    text = ring_scenario_toml(512, 1.0)
    assert len(text) > 1 << 16  # beyond the limit of other strings on the wire
    sc = parse_scenario(text, "<ring 512>")
    cfg = wire.decode(encode_run_config(sc, record=True, settings={"deadline": 2.0}), wire.RunConfig)
    assert cfg.toml == text and parse_scenario(cfg.toml, "<served>").n == 512


def test_a_scenario_text_beyond_the_readers_limit_is_refused():
    payload = wire.encode(wire.run_config("x" * (MAX_TEXT_BYTES + 1), "big", record=True))
    with pytest.raises(wire.WireError, match="scenario text too long"):
        wire.decode(payload, wire.RunConfig)
