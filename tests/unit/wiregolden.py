"""Golden wire samples: every message kind (and its optional-field variants) encoded, and a
seeded corpus of malformed payloads with the outcome of each (``ok`` or the rejection reason),
decoded as its own kind and as any kind.

``python tests/unit/wiregolden.py > tests/unit/wire_golden.json`` writes the file that
tests/unit/test_wire.py checks the wire module against; regenerate it only for a deliberate
change of the wire format (a new VERSION).
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import sys
from typing import Any

import msgpack
import numpy as np

from chatterfree.transport import wire

CTX = wire.Ctx(robots=4, edges=3)
SUBNORMAL = 5e-324
POSES = [[0.0, 1.0, 0.5], [-0.0, SUBNORMAL, math.pi], [3.0, -2.0, 0.1], [1e300, -1e-300, 7.0]]
LEADER = [1.0, 2.0, 0.5, 4.0, 1 / 3]


def samples() -> list[tuple[str, wire.Message]]:
    """A sample of every kind, with and without each optional field, built by the constructors."""
    sha = "0123456789abcdef" * 4
    return [
        ("clock", wire.clock(7, 0.35, [True, False, True], [True] * 4, [True, True, False, True], POSES, LEADER, [0.1, -0.2],
                             segment=1, hats=[[0.0, 0.1], None, [1.0, 2.0], [0.0, 0.0]])),
        ("clock", wire.clock(0, 0.0, [True] * 3, [True, False, False, False], [True] * 4, POSES, LEADER, [0.0, 0.0])),
        ("clock", wire.clock(12, 0.12, [True] * 3, [True] * 4, [True] * 4, POSES, LEADER, [0.5, 0.25], segment=2,
                             delays=[0, 1, 2, 3, 0, 0, 1, 2, 3, 4])),
        ("clock", wire.clock(2**40, 1e9, [False] * 3, [False] * 4, [False] * 4, [[-1.5, 2**-1074, 1e308]] * 4, [-1.5] * 5,
                             [SUBNORMAL, -SUBNORMAL], segment=300)),
        ("control", wire.control(np.int64(7), 4, [0.5, -0.0], u0_hat=(np.float64(0.1), 0.2))),
        ("control", wire.control(65536, 1, [1e-310, 12.5])),
        ("leader", wire.leader(7, [1.0, 2.0, 0.5], [0.3, np.float32(0.25)], [0.1, -0.2])),
        ("applied", wire.applied(7, [[0.5, 0.1]] * 4, [[0.5, 0.1], None, [1.0, 2.0], [0.0, 0.0]])),
        ("applied", wire.applied(9, [[0.5, 0.1]] * 4, [None] * 4, source=["on_time", "late", "held", "stopped"],
                                 control_tick=[9, 8, 7, None])),
        ("state", wire.state(7, 2, np.array([-0.0, SUBNORMAL, math.pi]))),
        ("event", wire.event(7, "edge_down", "warn", {"edge": np.array([1, 2]), "why": "inject", "dt": 0.5, "n": None})),
        ("event", wire.event(0, "start", "info")),
        ("event", wire.event(3, "x" * 40, "error", {"nested": {"a": [1, 2.5, "s", True, None, {"b": -7}]}, "big": 2**63 - 1,
                                                   "neg": -2**63, "text": "é" * 200})),
        ("inject", wire.inject("c1", "drop", edge=[1, 2], duration=1.5)),
        ("inject", wire.inject("c2", "isolate", robot=3)),
        ("inject", wire.inject("c3", "drop_leader", robot=1, duration=0.0)),
        ("inject", wire.inject("c4", "restore")),
        ("done", wire.done(400, sha, "completed", POSES, LEADER)),
        ("done", wire.done(3, sha, "interrupted", POSES, LEADER, 5)),
        ("report", wire.report("follower", 3, {"stale": 2}, {"ticks": 400, "cpu": [0.1, 0.2], "nested": {"a": True}})),
        ("report", wire.report("world", 0)),
        ("run_config", wire.run_config("name = 'x'\n" * 20, "paper", record=True, settings={"deadline": 2.0})),
        ("run_config", wire.run_config("", "/tmp/a.toml", record=False)),
    ]


def _mutations(rng: random.Random, base: dict[str, Any]) -> dict[str, Any]:
    """A valid map with one to three of its fields dropped, replaced or added."""
    out = dict(base)
    values = [None, True, False, 0, -1, 1, 2, 5, 2**40, 1.0, -0.5, float("nan"), float("inf"), "", "x", "fatal",
              "0" * 64, b"bin", [], [1.0], [1.0, 2.0], [1.0, 2.0, 3.0], [1, 2], [True] * 4, [[1.0, 2.0, 3.0]] * 4,
              [[1.0, 2.0]] * 4, [None] * 4, {}, {"a": 1}, {"a": b"b"}, {"a": float("nan")}, [1, 2, 3], "drop", "isolate"]
    every = sorted({f.name for _c, flds, _w in wire.SCHEMAS.values() for f in flds} | {"v", "kind", "extra_field"})
    own = [f.name for f in wire.SCHEMAS[base["kind"]][1]]
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        name = rng.choice(own if rng.random() < 0.85 else every)
        if rng.random() < 0.25 and name in out:
            del out[name]
        else:
            out[name] = rng.choice(values)
    return out


def corpus(seed: int = 25, count: int = 600) -> list[tuple[str, bytes]]:
    """Malformed payloads: mutated valid maps, cut and spliced bytes, and a few hand-made ones."""
    rng = random.Random(seed)
    valid = [wire.to_map(m) for _k, m in samples() if len(wire.encode(m)) < 400]
    out: list[tuple[str, bytes]] = [("state", p) for p in (b"", b"\xc1", b"\x92\x01", b"\xa2\xff\xfe", b"\x81\x01\x02",
                                                           msgpack.packb({"v": 2}) + b"\x00")]
    for _ in range(count):
        base = rng.choice(valid)
        kind = base["kind"]
        r = rng.random()
        if r < 0.6:
            out.append((kind, msgpack.packb(_mutations(rng, base), use_bin_type=True)))
        elif r < 0.8:
            packed = msgpack.packb(base, use_bin_type=True)
            cut = rng.randrange(len(packed))
            out.append((kind, packed[:cut] if rng.random() < 0.5 else packed[:cut] + bytes([rng.randrange(256)]) + packed[cut + 1:]))
        else:
            packed = msgpack.packb(base, use_bin_type=True)
            out.append((kind, packed + msgpack.packb(rng.choice([0, {}, {1: 2}, "x"])) if rng.random() < 0.5
                        else msgpack.packb({**base, "extra_field": {1: 2} if rng.random() < 0.5 else [[[[[[[[[[1]]]]]]]]]]})))
    return out


def outcome(payload: bytes, kind: str | None) -> str:
    """``ok`` or the reason the payload is rejected for, decoded as ``kind`` (None: any kind)."""
    try:
        if kind is None:
            wire.decode_any(payload, CTX)
        else:
            wire.decode(payload, wire.SCHEMAS[kind][0], CTX)
    except wire.WireError as exc:
        return exc.reason
    return "ok"


def corpus_digest() -> str:
    """The corpus's fingerprint: the golden outcomes hold only for the same payloads."""
    return hashlib.sha256(b"".join(len(p).to_bytes(4, "big") + k.encode() + p for k, p in corpus())).hexdigest()


def golden() -> dict[str, Any]:
    return {
        "samples": [{"kind": k, "hex": wire.encode(m).hex()} for k, m in samples()],
        "corpus_sha256": corpus_digest(),
        "rejections": [f"{outcome(p, k)} {outcome(p, None)}" for k, p in corpus()],
    }


if __name__ == "__main__":
    json.dump(golden(), sys.stdout, indent=1)
    sys.stdout.write("\n")
