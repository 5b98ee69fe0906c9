"""Gains and settling times: the paper's formulas (eqs. 23-25 and 35) and a bound that holds.

The paper's settling time uses a constant N_K of Assumption 4 that it never fixes; we read it
as N*K with K a parameter ("the paper's formula"). Its proof has inequalities pointing the
wrong way (eqs. 15-16), so we also give a bound that holds (docs/paper.md, "Gains and settling
time"), proved for the single-integrator closed loop xi' = -alpha M xi - beta sig(M xi)^gamma
with V = xi^T M xi / 2:

    V' <= -a V - b V^p,  p = (1 + gamma)/2,  a = 2 alpha lambda_min(M),  b = beta (2 lambda_min(M))^p
    =>  t_s <= ln(1 + (a/b) V0^(1-p)) / (a (1-p))     (alpha = 0: V0^(1-p) / (b (1-p)))

For fixed_time (u = -alpha sig(e)^p - beta sig(e)^q, p > 1 > q) with n agents:
    V' <= -A V^P - B V^Q,  P = (1+p)/2, Q = (1+q)/2,
    A = alpha n^((1-p)/2) (2 lambda_min)^P,  B = beta (2 lambda_min)^Q
    =>  t_s <= 1/(A (P-1)) + 1/(B (1-Q))   for every initial state.

These bounds are for the continuous-time loop. A sampled run (zero-order hold, step h) does
not settle in finite time: near zero its feedback is linear, w_i = s_i e_i with s_i the slope
of e -> w at 0 under the discretisation, so the disagreement follows xi <- (I - h S M) xi and
shrinks by rho = spectral radius of (I - h S M) per tick (:func:`sampled_tail_rate`). For the
default implicit-network evaluation of a law steeper than linear at 0 (continuous, sign,
fixed_time), h S = K^-1 with K = diag(2 d_i + a_i0), the agents' Gershgorin weights, and a
decade of disagreement costs h ln 10 / -ln(1 - lambda_min(K^-1 M)) ~ h ln 10 / lambda_min s.
"""

from __future__ import annotations

import math

import numpy as np


def alpha_min(rho: float, eig: np.ndarray) -> float:
    """Eq. (24): alpha >= rho * lambda_max(M) / lambda_min(M)^2."""
    lmin, lmax = float(eig[0]), float(eig[-1])
    return rho * lmax / (lmin * lmin)


def _quad(m: np.ndarray, xi0: np.ndarray) -> float:
    """xi0^T (M kron I_m) xi0 for xi0 of shape (n, m)."""
    xi0 = np.asarray(xi0, dtype=np.float64).reshape(m.shape[0], -1)
    return float(np.einsum("im,ij,jm->", xi0, m, xi0))


def paper_settling_time(beta: float, m: np.ndarray, xi0: np.ndarray, k: float) -> float:
    """Eq. (23): t_s = sqrt(xi0^T (M kron I) xi0) sqrt(lambda_max) / (beta lambda_min N K), N = n*m."""
    eig = np.linalg.eigvalsh(m)
    lmin, lmax = float(eig[0]), float(eig[-1])
    big_n = np.asarray(xi0).size
    return math.sqrt(_quad(m, xi0)) * math.sqrt(lmax) / (beta * lmin * big_n * k)


def paper_beta(t_s: float, m: np.ndarray, xi0: np.ndarray, k: float, d0: float = 0.0) -> float:
    """Eq. (25): the smallest beta for a target settling time t_s."""
    eig = np.linalg.eigvalsh(m)
    lmin, lmax = float(eig[0]), float(eig[-1])
    big_n = np.asarray(xi0).size
    return math.sqrt(_quad(m, xi0)) * math.sqrt(lmax) / (t_s * lmin * big_n * k) * (1.0 + d0)


def paper_formation_settling_time(beta: float, m: np.ndarray, xi0: np.ndarray, nu: float, mu: float = 0.0) -> float | None:
    """Eq. (35): t_s = sqrt(xi0^T (M kron I) xi0) / (n (nu beta - mu)) * sqrt(lambda_max) / lambda_min."""
    eig = np.linalg.eigvalsh(m)
    lmin, lmax = float(eig[0]), float(eig[-1])
    n = int(m.shape[0])
    denom = n * (nu * beta - mu)
    if denom <= 0:
        return None
    return math.sqrt(_quad(m, xi0)) / denom * math.sqrt(lmax) / lmin


def bound_settling_time(kind: str, alpha: float, beta: float, gamma: float, m: np.ndarray, xi0: np.ndarray,
                        p: float = 1.5, q: float = 0.5) -> float | None:
    """Settling-time bound that holds (see the module doc) for one channel; None if none exists.

    xi0: initial disagreement x_i(0) - x_0(0) of the channel, shape (n,) or (n, m).
    """
    eig = np.linalg.eigvalsh(m)
    lmin = float(eig[0])
    if lmin <= 0:
        return None
    v0 = 0.5 * _quad(m, xi0)
    if v0 == 0:
        return 0.0
    if kind == "linear":
        return None  # exponential, never in finite time
    if kind == "fixed_time":
        n = int(m.shape[0])
        big_p, big_q = (1 + p) / 2, (1 + q) / 2
        a = alpha * n ** ((1 - p) / 2) * (2 * lmin) ** big_p
        b = beta * (2 * lmin) ** big_q
        return float(1.0 / (a * (big_p - 1)) + 1.0 / (b * (1 - big_q)))  # float ** float is typed Any: the bases are > 0
    g = 0.0 if kind == "sign" else gamma
    pp = (1 + g) / 2
    a = 2 * alpha * lmin
    b = beta * (2 * lmin) ** pp
    if a == 0:
        return float(v0 ** (1 - pp) / (b * (1 - pp)))
    return float(math.log(1 + (a / b) * v0 ** (1 - pp)) / (a * (1 - pp)))


def beta_for_bound(t_target: float, kind: str, alpha: float, gamma: float, m: np.ndarray, xi0: np.ndarray,
                   p: float = 1.5, q: float = 0.5) -> float | None:
    """Smallest beta whose bound is <= t_target (bisection on a decreasing function)."""
    def t_of(beta: float) -> float:
        t = bound_settling_time(kind, alpha, beta, gamma, m, xi0, p, q)
        return math.inf if t is None else t

    if kind == "linear":
        return None
    lo, hi = 1e-9, 1.0
    while t_of(hi) > t_target:
        hi *= 2
        if hi > 1e12:
            return None  # alpha alone cannot reach it and beta is unbounded
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_of(mid) > t_target:
            lo = mid
        else:
            hi = mid
    return hi


def tail_slopes(kind: str, alpha: float, beta: float, m: np.ndarray, h: float, scheme: str) -> np.ndarray | None:
    """Per agent, the slope at e = 0 of the sampled feedback e -> w (laws.Law.evaluate), or None
    where it is infinite (the explicit evaluation of a law steeper than linear at 0: it chatters).

    kappa_i = d_i + a_i0 (M's diagonal) and G_i = 2 d_i + a_i0 (M's absolute row sum) are the
    agents' weights of the implicit and implicit-network evaluations."""
    kappa = np.diag(m).astype(np.float64)
    gersh = np.abs(m).sum(axis=1).astype(np.float64)
    lin = 0.0 if kind == "fixed_time" else alpha
    if kind == "linear":  # phi(e) = (alpha + beta) e
        if scheme == "explicit":
            return np.full(m.shape[0], alpha + beta)
        if scheme == "implicit":  # w = alpha e + beta z, z (1 + h kappa beta) = e
            slopes: np.ndarray = alpha + beta / (1.0 + h * kappa * beta)
            return slopes
        network: np.ndarray = (alpha + beta) / (1.0 + h * gersh * (alpha + beta))
        return network
    # psi's slope at 0 is infinite (sig^gamma, gamma < 1; sign; sig^q, q < 1)
    if scheme == "explicit":
        return None
    if scheme == "implicit":  # w = a e + psi(z), z + h kappa psi(z) = e: psi(z) -> e / (h kappa)
        local: np.ndarray = lin + 1.0 / (h * kappa)
        return local
    steep: np.ndarray = 1.0 / (h * gersh)  # z + h G phi(z) = e: w = (e - z) / (h G), z / e -> 0
    return steep


def sampled_tail_rate(kind: str, alpha: float, beta: float, m: np.ndarray, h: float, scheme: str) -> float | None:
    """The rate r (1/s) at which a sampled run's disagreement shrinks near zero, ~exp(-r t):
    r = -ln(rho) / h with rho the spectral radius of I - h S M (S = diag(:func:`tail_slopes`)).
    None where there is no linear tail (rho >= 1, or an infinite slope); inf for a dead-beat
    loop (rho = 0). Assumes every link up without delay or loss, as the bound does."""
    if float(np.linalg.eigvalsh(m)[0]) <= 0:
        return None  # a robot the leader cannot reach: no convergence at all
    slopes = tail_slopes(kind, alpha, beta, m, h, scheme)
    if slopes is None:
        return None
    root = np.sqrt(h * slopes)
    eig = np.linalg.eigvalsh(root[:, None] * m * root[None, :])  # the spectrum of h S M (similar, symmetric)
    rho = float(np.max(np.abs(1.0 - eig)))
    if rho >= 1.0:
        return None
    if rho == 0.0:
        return math.inf
    return -math.log(rho) / h


def decade_time(rate: float | None) -> float | None:
    """Seconds per decade of disagreement at ``rate`` (1/s): ln 10 / rate."""
    if rate is None:
        return None
    return 0.0 if math.isinf(rate) else math.log(10.0) / rate
