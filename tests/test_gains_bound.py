"""Settling-time bound of paper-notes section 2 against accurate simulation, and eq. (23)-(25).

The closed loop is the single-integrator consensus error system

    xi' = -alpha M xi - beta sig(M xi)^gamma,   V = xi^T M xi / 2.

How it is simulated, and why that cannot make convergence look faster than it is:
a fixed-step sampled law (explicit or the project's implicit-network evaluation) changes the
dynamics near xi = 0 (explicit chatters, implicit-network turns into a geometric contraction
whose rate depends on h), so it could report either a too-early or a too-late settling. We
integrate instead with an adaptive Dormand-Prince 5(4) pair under a tight *relative* error
tolerance (rtol 1e-10 per step, absolute floor 1e-300): the step shrinks as the state
approaches the finite-time singularity, so the computed V(t) is the true flow to ~1e-9
relative all the way down. The integrator is validated against the closed-form settling
time of the scalar case (n = 1), for which the bound is exact.

What is compared: the comparison lemma behind the bound, V' <= -a V - b V^p, implies that V
reaches r*V0 no later than T(V0) - T(r V0), where T(.) is the bound as a function of the
initial level. We check that at every level r = 1e-1, ..., 1e-12 (the crossing time is
interpolated in log V inside the step), which is stronger than comparing one "settling
time" with T(V0). The last level, V <= 1e-12 V0, is the measured settling time; it is
checked against ``bound_settling_time`` directly as well.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from chatterfree.consensus.gains import (
    alpha_min,
    beta_for_bound,
    bound_settling_time,
    paper_beta,
    paper_settling_time,
)
from chatterfree.consensus.graph import m_matrix
from chatterfree.consensus.scenario import load_scenario

LEVELS = tuple(10.0 ** -k for k in range(1, 13))

# Dormand-Prince 5(4) tableau
_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_B5 = np.array([35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0])
_B4 = np.array([5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40])


def _sig(z, g):
    return np.sign(z) * np.abs(z) ** g


def crossing_times(m, alpha, beta, gamma, xi0, t_max, rtol=1e-10, fixed_time=None):
    """Times at which V first drops to r*V0 for r in LEVELS (adaptive DP45, see module doc)."""
    if fixed_time is None:
        def f(x):
            e = m @ x
            return -alpha * e - beta * _sig(e, gamma)
    else:
        p, q = fixed_time

        def f(x):
            e = m @ x
            return -alpha * _sig(e, p) - beta * _sig(e, q)

    def v_of(x):
        return 0.5 * float(x @ m @ x)

    x = np.asarray(xi0, dtype=np.float64).copy()
    v0 = v_of(x)
    t, h = 0.0, 1e-4 * t_max
    out = []
    k = [None] * 7
    k[0] = f(x)
    v_prev = v0
    while len(out) < len(LEVELS):
        if t > t_max:
            out += [math.inf] * (len(LEVELS) - len(out))
            break
        for i in range(1, 7):
            k[i] = f(x + h * sum(a * kk for a, kk in zip(_A[i], k)))
        x5 = x + h * sum(b * kk for b, kk in zip(_B5, k))
        x4 = x + h * sum(b * kk for b, kk in zip(_B4, k))
        scale = 1e-300 + rtol * np.maximum(np.abs(x), np.abs(x5)).max()
        err = float(np.abs(x5 - x4).max()) / scale
        if err <= 1.0:
            v_new = v_of(x5)
            while len(out) < len(LEVELS) and v_new <= LEVELS[len(out)] * v0:
                target = LEVELS[len(out)] * v0
                # interpolate in log V inside the accepted step (V is monotone: V' <= 0)
                lp, ln_, lt = math.log(v_prev), math.log(max(v_new, 1e-300)), math.log(target)
                frac = 1.0 if lp == ln_ else (lp - lt) / (lp - ln_)
                out.append(t + h * min(max(frac, 0.0), 1.0))
            t += h
            x = x5
            k[0] = k[6]  # FSAL
            v_prev = v_new
        h *= min(5.0, max(0.2, 0.9 * (1.0 / max(err, 1e-16)) ** 0.2))
    return v0, out


def comparison_times(kind, alpha, beta, gamma, m, xi0):
    """T(V0) - T(r V0): the comparison ODE's time to fall from V0 to r V0 (V scales as xi^2)."""
    t0 = bound_settling_time(kind, alpha, beta, gamma, m, xi0)
    return t0, [t0 - bound_settling_time(kind, alpha, beta, gamma, m, xi0 * math.sqrt(r)) for r in LEVELS]


@st.composite
def pinned_connected(draw):
    n = draw(st.integers(2, 6))
    edges = {}
    for k in range(2, n + 1):  # random spanning tree
        edges[(draw(st.integers(1, k - 1)), k)] = None
    extra = [(i, j) for i in range(1, n + 1) for j in range(i + 1, n + 1) if (i, j) not in edges]
    for e in draw(st.lists(st.sampled_from(extra), unique=True, max_size=4)) if extra else []:
        edges[e] = None
    w = st.floats(0.2, 3.0)
    edge_list = [(i, j, draw(w)) for (i, j) in sorted(edges)]
    pins = [0.0] * n
    for r in draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=n, unique=True)):
        pins[r] = draw(w)
    return n, m_matrix(n, edge_list, pins)


@pytest.mark.parametrize("alpha,beta,gamma,m,x0", [(1.0, 1.0, 0.5, 1.0, 3.0), (0.0, 2.0, 0.3, 0.7, -5.0), (2.0, 0.5, 0.8, 2.5, 0.4)])
def test_integrator_reproduces_the_scalar_closed_form(alpha, beta, gamma, m, x0):
    """n = 1: e = m xi obeys e' = -m (alpha e + beta sig(e)^gamma) and settles exactly at
    ln(1 + alpha/beta |e0|^(1-gamma)) / (m alpha (1-gamma)) (alpha = 0: |e0|^(1-gamma)/(m beta (1-gamma))),
    which equals the bound: every level crossing must match the comparison ODE to ~1e-7."""
    mm = np.array([[m]])
    xi0 = np.array([x0])
    e0 = abs(m * x0)
    exact = (e0 ** (1 - gamma) / (m * beta * (1 - gamma)) if alpha == 0
             else math.log(1 + alpha / beta * e0 ** (1 - gamma)) / (m * alpha * (1 - gamma)))
    t_bound, expected = comparison_times("continuous", alpha, beta, gamma, mm, xi0)
    assert t_bound == pytest.approx(exact, rel=1e-12)
    _, got = crossing_times(mm, alpha, beta, gamma, xi0, 2 * exact)
    np.testing.assert_allclose(got, expected, rtol=1e-7)


@settings(max_examples=30, deadline=None)
@given(pinned_connected(), st.data())
def test_measured_settling_never_exceeds_the_bound(graph, data):
    n, m = graph
    alpha = data.draw(st.sampled_from([0.0, 0.1, 0.5, 1.0, 3.0]), label="alpha")
    beta = data.draw(st.floats(0.2, 4.0), label="beta")
    gamma = data.draw(st.floats(0.1, 0.9), label="gamma")
    xi0 = np.array(data.draw(st.lists(st.floats(-10, 10), min_size=n, max_size=n), label="xi0"))
    if float(xi0 @ m @ xi0) < 1e-6:
        xi0 = xi0 + 1.0
    t_bound, expected = comparison_times("continuous", alpha, beta, gamma, m, xi0)
    _, got = crossing_times(m, alpha, beta, gamma, xi0, 1.5 * t_bound)
    settle = got[-1]
    assert settle <= t_bound, f"measured {settle} > bound {t_bound}"
    for r, g, e in zip(LEVELS, got, expected):
        assert g <= e * (1 + 1e-7) + 1e-12, f"V reached {r:g} V0 at {g}, comparison ODE at {e}"


@settings(max_examples=8, deadline=None)
@given(pinned_connected(), st.data())
def test_fixed_time_bound_holds_for_any_initial_state(graph, data):
    n, m = graph
    alpha, beta = data.draw(st.floats(0.3, 3.0)), data.draw(st.floats(0.3, 3.0))
    p, q = data.draw(st.floats(1.2, 2.0)), data.draw(st.floats(0.2, 0.8))
    xi0 = np.array(data.draw(st.lists(st.floats(-20, 20), min_size=n, max_size=n)))
    if float(xi0 @ m @ xi0) < 1e-6:
        xi0 = xi0 + 1.0
    t_bound = bound_settling_time("fixed_time", alpha, beta, 0.5, m, xi0, p=p, q=q)
    assert t_bound == bound_settling_time("fixed_time", alpha, beta, 0.5, m, 100 * xi0, p=p, q=q)
    _, got = crossing_times(m, alpha, beta, None, xi0, 1.5 * t_bound, fixed_time=(p, q))
    assert got[-1] <= t_bound


def test_bound_is_not_vacuous_on_the_paper_ring():
    """On the paper's ring the measured settling is a sizeable share of the bound (notes: 25-50 %),
    so the property test above compares against something that could be violated."""
    sc = load_scenario("paper")
    m = m_matrix(sc.n, sc.base_edges, sc.base_pins)
    rng = np.random.default_rng(7)
    shares = []
    for gamma in (0.2, 0.5, 0.78):
        xi0 = rng.uniform(-3, 3, sc.n)
        t_bound = bound_settling_time("continuous", 0.5, 0.5, gamma, m, xi0)
        _, got = crossing_times(m, 0.5, 0.5, gamma, xi0, 1.5 * t_bound)
        shares.append(got[-1] / t_bound)
    assert all(0.1 < s <= 1.0 for s in shares), shares


def test_bound_special_cases():
    m = np.array([[2.0, -1.0], [-1.0, 1.5]])
    xi0 = np.array([1.0, -2.0])
    assert bound_settling_time("linear", 1.0, 1.0, 0.5, m, xi0) is None
    assert bound_settling_time("continuous", 1.0, 1.0, 0.5, m, np.zeros(2)) == 0.0
    assert bound_settling_time("continuous", 1.0, 1.0, 0.5, np.array([[1.0, -1.0], [-1.0, 1.0]]), xi0) is None
    # more gain, shorter bound; larger initial error, longer bound
    t = bound_settling_time("continuous", 1.0, 1.0, 0.5, m, xi0)
    assert bound_settling_time("continuous", 1.0, 2.0, 0.5, m, xi0) < t
    assert bound_settling_time("continuous", 2.0, 1.0, 0.5, m, xi0) < t
    assert bound_settling_time("continuous", 1.0, 1.0, 0.5, m, 3 * xi0) > t
    # the alpha = 0 branch is the limit of the general one
    assert bound_settling_time("continuous", 1e-9, 1.0, 0.5, m, xi0) == pytest.approx(
        bound_settling_time("continuous", 0.0, 1.0, 0.5, m, xi0), rel=1e-6)
    # sign law: gamma -> 0 in the same formula, with (n, m)-shaped states
    xi2 = np.array([[1.0, 0.5], [-2.0, 0.1]])
    assert bound_settling_time("sign", 1.0, 1.0, 0.7, m, xi2) == pytest.approx(
        bound_settling_time("continuous", 1.0, 1.0, 0.0, m, xi2), rel=1e-12)


def test_beta_for_bound_inverts_the_bound():
    m = m_matrix(4, [(1, 2, 1.0), (2, 3, 1.0), (3, 4, 1.0), (4, 1, 1.0)], [1.0, 0, 0, 0])
    xi0 = np.array([1.0, -2.0, 0.5, 3.0])
    for kind, alpha in (("continuous", 0.5), ("continuous", 0.0), ("sign", 0.2)):
        beta = beta_for_bound(7.0, kind, alpha, 0.5, m, xi0)
        assert bound_settling_time(kind, alpha, beta, 0.5, m, xi0) == pytest.approx(7.0, rel=1e-6)
        assert bound_settling_time(kind, alpha, beta * 0.99, 0.5, m, xi0) > 7.0
    assert beta_for_bound(7.0, "linear", 0.5, 0.5, m, xi0) is None


def test_paper_formulas_eqs_23_to_25():
    m = np.array([[2.0, -1.0], [-1.0, 1.0]])
    eig = np.linalg.eigvalsh(m)
    xi0 = np.array([[1.0, 2.0], [-1.0, 0.5]])  # n = 2, m = 2 -> N = 4
    quad = float(np.einsum("im,ij,jm->", xi0, m, xi0))
    expected = math.sqrt(quad) * math.sqrt(eig[-1]) / (3.0 * eig[0] * 4 * 2.0)
    assert paper_settling_time(3.0, m, xi0, k=2.0) == pytest.approx(expected, rel=1e-12)
    # eq. (25) is eq. (23) solved for beta (with d0 = 0)
    assert paper_beta(paper_settling_time(3.0, m, xi0, 2.0), m, xi0, 2.0) == pytest.approx(3.0, rel=1e-12)
    # eq. (24)
    assert alpha_min(0.0, eig) == 0.0
    assert alpha_min(2.0, eig) == pytest.approx(2.0 * eig[-1] / eig[0] ** 2, rel=1e-12)
