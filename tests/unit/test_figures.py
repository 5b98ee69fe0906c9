"""Paper figures: three valid PNGs of reasonable size."""

from __future__ import annotations

import struct

import numpy as np

from chatterfree.consensus.trace import Trace
from chatterfree.drawing.figures import write_figures


def synth(n=4, k_ticks=300, dt=0.02):
    t = np.arange(k_ticks + 1) * dt
    ang = 2 * np.pi * np.arange(n) / n
    offsets = 0.5 * np.c_[np.cos(ang), np.sin(ang)]
    th0 = 0.2 * t
    leader = np.c_[1.5 * np.sin(th0), 1.5 * (1 - np.cos(th0)), th0, np.full(k_ticks + 1, 0.3), np.full(k_ticks + 1, 0.2)]
    decay = np.exp(-t[:, None] / (1.0 + 0.3 * np.arange(n)))[:, :, None]
    pos = leader[:, None, :2] + offsets[None] + decay * np.array([0.4, -0.3])
    poses = np.concatenate([pos, np.repeat(th0[:, None, None], n, axis=1)], axis=2)
    u = np.zeros((k_ticks, n, 2))
    u[:, :, 0] = 0.3 + 0.1 * decay[:-1, :, 0]
    u[:, :, 1] = 0.2 + 0.05 * np.sign(np.sin(7 * t[:-1]))[:, None]
    edges = [(i + 1, (i + 1) % n + 1) for i in range(n)]
    tr = Trace(dt=dt, poses=poses, commanded=u.copy(), applied=u, leader=leader,
               edge_up=np.ones((k_ticks, n), bool), pin_up=np.ones((k_ticks, n), bool))
    return tr, offsets, edges


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_write_figures(tmp_path):
    tr, offsets, edges = synth()
    paths = write_figures(tr, offsets, edges, tmp_path / "fig", obstacles=[(1.0, 1.0, 0.2)],
                          settling_time=3.2, bound_time=4.5, tol=0.05)
    assert [p.name for p in paths] == ["formation.png", "inputs.png", "error.png"]
    for p in paths:
        data = p.read_bytes()
        w, h = png_size(data)
        assert 600 <= w <= 3000 and 400 <= h <= 3000
        assert 20_000 < len(data) < 2_000_000


def test_write_figures_many_robots_no_extras(tmp_path):
    tr, offsets, edges = synth(n=16, k_ticks=100)
    paths = write_figures(tr, offsets, edges, tmp_path)
    assert all(p.exists() and p.stat().st_size > 10_000 for p in paths)
