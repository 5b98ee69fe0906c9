"""The sampled tail rate (summary.json ``sampled_tail``, ``chatterfree gains``) against runs.

Each case runs a scenario in process, measures the time one decade of disagreement takes in
the run's trace, and compares it with the prediction of ``gains.sampled_tail_rate``.

The measurement: the worst robot's |xi| of one channel (consensus coordinates, as the
summary's bound uses them), fitted with a straight line in log10 over the ticks from where it
first falls below 1e-7 to where it first falls below 1e-11. Why the tolerance is 1e-3
(relative) for the u1 channel of the chained form, which is an exact integrator under the
zero-order hold (xi1 = theta, theta' = omega = u1):

* the linearisation: the implicit-network slope at e differs from its limit 1/(h G_i) by the
  share z/e of the backward-Euler root, about e^(1/gamma - 1) / (h G_i beta)^(1/gamma); for
  gamma <= 1/2 (the cases here) and the smallest h G_i beta here (> 0.01) that is below 1e-3
  at the top of the window (1e-7), and it shrinks by at least a decade with every decade of
  the window (for gamma near 1 it shrinks far more slowly: such a law is measured deeper);
* the faster modes of I - K^-1 M: by the time |xi| is below 1e-7 they are more than 15
  decades below the slowest one in every case here (((1 - lambda_2) / (1 - lambda_1))^ticks
  for the ticks already run);
* rounding: |xi| >= 1e-11 against a resolution of about 1e-15 (theta of order 1), 1e-4
  relative per sample, averaged over hundreds of samples by the fit.

The u2 channel of the chained form carries xi3, which no input drives: its tail is the rate
k0 |omega0| of the continuous-time xi3 equation, reached only after tens of seconds. The
sampled step departs from that equation at first order in x = h k0 |omega0|, so that case is
compared within a relative x (0.33 % for ``paper``; measured 0.13 % at dt = 0.01, 0.02 % at
dt = 0.005).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from chatterfree.consensus.gains import decade_time, sampled_tail_rate
from chatterfree.consensus.graph import m_matrix
from chatterfree.consensus.scenario import Scenario, load_scenario
from chatterfree.consensus.summary import build_summary, consensus_disagreement
from chatterfree.consensus.vectorized import run_vectorized

REL = 1e-3


def measured_decade_s(sc: Scenario, channel: int, top: float = 1e-7, bottom: float = 1e-11) -> float:
    """Seconds per decade of the worst robot's |xi| in ``channel`` over [bottom, top] of a run."""
    tr = run_vectorized(sc)
    xi = np.array([consensus_disagreement(sc, tr.poses[k], tr.leader[k])[:, channel] for k in range(tr.ticks + 1)])
    worst = np.abs(xi).max(axis=1)
    first = int(np.argmax(worst < top))
    last = first + int(np.argmax(worst[first:] < bottom))
    assert worst[first] < top and worst[last] < bottom and last - first > 50, "the run does not cover the window"
    t = np.arange(first, last + 1) * sc.dt
    slope = np.polyfit(t, np.log10(worst[first:last + 1]), 1)[0]
    return float(-1.0 / slope)


def random_graph(seed: int) -> dict[str, object]:
    """A connected 4-robot graph (a ring with random weights, maybe a chord), random pins
    (at least one), random gains and gamma, as changes to ``paper``."""
    rng = np.random.default_rng(seed)
    edges: list[list[float]] = [[1, 2, 1.0], [2, 3, 1.0], [3, 4, 1.0], [4, 1, 1.0]]
    if rng.random() < 0.5:
        edges.append([1, 3, 1.0])
    for e in edges:
        e[2] = round(float(rng.uniform(0.5, 2.0)), 3)
    pins = [round(float(rng.uniform(0.5, 2.0)), 3) if rng.random() < 0.5 else 0.0 for _ in range(4)]
    pins[int(rng.integers(4))] = round(float(rng.uniform(0.5, 2.0)), 3)
    changes: dict[str, object] = {"graph.edges": [[int(i), int(j), w] for i, j, w in edges], "dt": 0.005, "duration": 8.0,
                                  "law.gamma": round(float(rng.uniform(0.3, 0.5)), 3),
                                  "law.u1.alpha": round(float(rng.uniform(1.0, 5.0)), 3),
                                  "law.u1.beta": round(float(rng.uniform(1.0, 5.0)), 3)}
    for r, pin in enumerate(pins):
        changes[f"robots[{r}].pin"] = pin
    return changes


@pytest.mark.parametrize("changes", [{"duration": 8.0}, {"duration": 8.0, "dt": 0.002}, {"duration": 8.0, "law.kind": "sign"},
                                     random_graph(1), random_graph(2), random_graph(3)],
                         ids=["paper", "paper-dt0.002", "paper-sign", "random-1", "random-2", "random-3"])
def test_the_u1_tail_of_a_run_takes_the_predicted_time_per_decade(changes):
    sc = load_scenario("paper").with_changes(changes)
    predicted = build_summary(sc, run_vectorized(sc.with_changes({"duration": 2 * sc.dt})), engine="x")["sampled_tail"]["u1"]
    assert predicted["decade_s"] == pytest.approx(measured_decade_s(sc, 0), rel=REL)
    # the formula of the issue and docs/paper.md: h ln 10 / -ln(1 - lambda_min(K^-1 M)), K = diag(2 d_i + a_i0)
    m = m_matrix(sc.n, sc.base_edges, sc.base_pins)
    lam = float(np.linalg.eigvals(np.diag(1.0 / np.abs(m).sum(axis=1)) @ m).real.min())
    assert predicted["decade_s"] == pytest.approx(sc.dt * math.log(10) / -math.log(1 - lam), rel=1e-9)


def test_the_chained_u2_tail_is_the_decay_of_xi3():
    sc = load_scenario("paper")
    s = build_summary(sc, run_vectorized(sc.with_changes({"duration": 2 * sc.dt})), engine="x")
    omega0 = 1.0 / 3.0  # paper's leader turns at 1/3 rad/s
    xi3 = math.log(10) / (sc.formation.k0 * omega0)
    assert s["sampled_tail"]["u2"]["decade_s"] == pytest.approx(xi3, rel=1e-12)
    assert s["sampled_tail"]["consensus"] == s["sampled_tail"]["u2"]
    assert s["sampled_tail"]["u2"]["decade_s"] == pytest.approx(measured_decade_s(sc, 1), rel=sc.dt * sc.formation.k0 * omega0)


def test_no_tail_where_the_sampled_law_has_none():
    """The explicit evaluation of sig^gamma has an infinite slope at 0 (it chatters); a user law
    has no formula; M singular (a robot the leader cannot reach) never converges."""
    m = m_matrix(4, [(1, 2, 1.0), (2, 3, 1.0), (3, 4, 1.0), (4, 1, 1.0)], [1.0, 0.0, 0.0, 0.0])
    assert sampled_tail_rate("continuous", 1.0, 1.0, m, 0.01, "explicit") is None
    assert sampled_tail_rate("continuous", 1.0, 1.0, m_matrix(2, [], [1.0, 0.0]), 0.01, "implicit-network") is None
    # the linear law under its explicit evaluation: I - h (alpha + beta) M, stable only for small h
    assert sampled_tail_rate("linear", 1.0, 1.0, m, 0.01, "explicit") is not None
    assert sampled_tail_rate("linear", 100.0, 100.0, m, 0.01, "explicit") is None
    assert decade_time(None) is None and decade_time(math.inf) == 0.0
