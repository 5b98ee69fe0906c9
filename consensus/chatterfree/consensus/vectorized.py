"""The vectorised in-process engine: the run of :func:`engine.run_inproc`, all agents at once.

``run_vectorized(sc)`` evaluates eq. (6) for every follower per tick with numpy instead of
calling :meth:`FollowerController.step` once per agent, and gives the same
``trajectory_sha256``: every float operation of the per-agent path is done on arrays, in
the same order, with the same rounding.

* Link states come from the scenario's own :class:`TopologyTimeline`
  (:meth:`~TopologyTimeline.advance_many`: switching, Bernoulli and Gilbert-Elliott loss,
  scripted events; the same random draws as tick-by-tick).
* Sums over neighbours run column by column over a padded table of neighbours sorted by
  id, so every agent adds its terms in the order :func:`views.neighbour_inputs` gives
  them; a padding entry adds 0.0, which leaves a sum that starts at +0.0 unchanged.
* Every law of :mod:`laws` (continuous, sign, linear, fixed_time) under every
  discretisation, elementwise: the closed form for gamma = 1/2, Newton and bisection
  with the reference's stopping rules per element otherwise; powers through
  ``np.sqrt`` / ``np.float_power`` as :func:`laws.power` does through ``math``.
* Both formation modes, both feed-forward modes (broadcast and estimated), actuator
  limits (the world's own :func:`engine.world_apply`), and the shared exact unicycle step.
* Communication delay (:mod:`.delay`): the formation coordinates and estimates of the last
  max-delay + 1 ticks are kept in ring buffers, and each neighbour term takes neighbour j's
  of tick max(k - d_ij(k), 0), as the per-agent engine does.

A run that diverges to infinity stops with OverflowError, as the per-agent engine stops
(there Python's ``**`` or ``math`` raises, at the same tick or the one after).

Exactness rests on numpy's float64 ``sin``, ``cos``, ``float_power`` and ``fmod`` giving the
bits of the C library that ``math`` uses. :func:`check_supported` probes this once per
process; on a numpy build where they differ the engine refuses with
:class:`VectorizedUnsupported`, as it does for any scenario feature it does not know.

Per tick (Jacobi: everybody reads the tick-k snapshot):

    c_j = coords(pose_j, p_j)                                (2, N), channel-major
    e_i = sum_j a_ij wrap(c_i - c_j) + a_i0 wrap(c_i - c_0)   neighbours in id order
    w_i = evaluate(e_i; h, kappa_i = d_i + a_i0, G_i = 2 d_i + a_i0)
    u_i = u_0 - w_i  ->  (v_i, omega_i)  ->  world_apply  ->  step_unicycles
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .engine import initial_poses, world_apply
from .kinematics import step_unicycles
from .laws import DISCRETISATIONS, LAWS, Law
from .references import leader_trajectory
from .topology import EVENT_OPS, LOSS_MODELS, LinkBlock, TopologyTimeline
from .trace import Diverged, Trace

if TYPE_CHECKING:
    from .scenario import Scenario

TWO_PI = 2.0 * math.pi
FORMATIONS = ("chained", "point-ahead")
FEEDFORWARDS = ("broadcast", "estimated")
BLOCK_DRAWS = 1 << 18  # link states are drawn in blocks of at most this many (tick, link) pairs
LINK_CACHE = 1024  # per-link-state weights kept for reuse


class VectorizedUnsupported(ValueError):
    """The vectorised engine cannot reproduce the per-agent reference for this scenario."""


# ------------------------------------------------------------------------------ support
@functools.cache
def numpy_mismatch() -> str | None:
    """Why numpy's float64 elementary functions differ from ``math`` here, or None.

    Probes sin, cos, fmod and float_power on a fixed sample (some thousand values) against
    the ``math`` module; a SIMD build with its own approximations shows up as mismatches.
    """
    rng = np.random.Generator(np.random.PCG64(20240611))
    ang = np.concatenate([rng.uniform(-60.0, 60.0, 4000), rng.uniform(-1e-3, 1e-3, 1000)])
    base = np.concatenate([rng.uniform(0.0, 10.0, 2000), np.exp(rng.uniform(-30.0, 8.0, 2000))])
    checks: list[tuple[str, np.ndarray, list[float]]] = [
        ("sin", np.sin(ang), [math.sin(a) for a in ang.tolist()]),
        ("cos", np.cos(ang), [math.cos(a) for a in ang.tolist()]),
        ("fmod", np.fmod(ang, TWO_PI), [math.fmod(a, TWO_PI) for a in ang.tolist()]),
        ("sqrt", np.sqrt(base), [math.sqrt(b) for b in base.tolist()]),
    ]
    for g in (0.3, 0.7, 1.5, 2.0, 1.0 / 0.7):
        checks.append((f"float_power(., {g:g})", np.float_power(base, g), [b**g for b in base.tolist()]))
    for name, got, want in checks:
        bad = int(np.count_nonzero(got != np.array(want)))
        if bad:
            return f"numpy's {name} differs from the math module in {bad} of {got.size} probes on this machine"
    return None


def unsupported_reasons(sc: Scenario) -> list[str]:
    """Everything about ``sc`` (or this machine) that the vectorised engine cannot reproduce."""
    why = []
    if sc.law.user is not None:
        why.append(f"a python law ({sc.law.user.entry}) is evaluated agent by agent")
    elif sc.law.kind not in LAWS:
        why.append(f"law kind {sc.law.kind!r}")
    if sc.law.discretisation not in DISCRETISATIONS:
        why.append(f"discretisation {sc.law.discretisation!r}")
    if sc.formation.kind not in FORMATIONS:
        why.append(f"formation kind {sc.formation.kind!r}")
    if sc.feedforward not in FEEDFORWARDS:
        why.append(f"feedforward {sc.feedforward!r}")
    top = sc.topology
    if top.loss.kind not in LOSS_MODELS:
        why.append(f"loss model {top.loss.kind!r}")
    for ev in top.events:
        if ev.op not in EVENT_OPS[:3]:
            why.append(f"link event op {ev.op!r}")
    if sc.law.kind in LAWS:
        la, lb = sc.law.laws()
        if (la.kind, la.gamma, la.p, la.q) != (lb.kind, lb.gamma, lb.p, lb.q):
            why.append("channels with different law kinds or exponents")
    platform = numpy_mismatch()
    if platform:
        why.append(platform)
    return why


def check_supported(sc: Scenario) -> None:
    """Raise :class:`VectorizedUnsupported` naming every reason ``run_vectorized`` cannot run ``sc``."""
    why = unsupported_reasons(sc)
    if why:
        raise VectorizedUnsupported(f"the vectorized engine cannot run scenario {sc.name!r} exactly: " + "; ".join(why)
                                    + " (use the inproc engine)")


# ------------------------------------------------------------------------------ elementwise law
def _power(r: np.ndarray, g: float) -> np.ndarray:
    """:func:`laws.power` on arrays: np.sqrt for g = 1/2, the C library's pow otherwise."""
    out: np.ndarray = np.sqrt(r) if g == 0.5 else np.float_power(r, g)
    return out


def _zero_to(x: np.ndarray, out: np.ndarray, value: float | np.ndarray = 0.0) -> np.ndarray:
    """``out`` with the entries where x == 0 replaced (``... if x != 0.0 else value``)."""
    zero = x == 0.0
    if np.count_nonzero(zero):
        out = np.where(zero, value, out)
    return out


class LawArrays:
    """:meth:`Law.evaluate` for the two channels of all agents: arrays of shape (2, N)."""

    def __init__(self, laws: tuple[Law, Law], scheme: str, h: float) -> None:
        la, lb = laws
        self.kind, self.gamma, self.p, self.q = la.kind, la.gamma, la.p, la.q
        self.scheme = scheme
        self.h = h
        self.lin = np.array([[la.linear_gain], [lb.linear_gain]])  # per-channel gains, (2, 1)
        self.alpha = np.array([[la.alpha], [lb.alpha]])
        self.beta = np.array([[la.beta], [lb.beta]])

    PREPARED = ("c", "a1", "cb", "c_zero", "c_pos", "cb2", "a1x4")

    def prepare(self, kappa: np.ndarray, gersh: np.ndarray) -> dict[str, Any]:
        """Per-agent constants of the backward-Euler solves for one link state (also returned,
        so that a link state seen again can :meth:`load` them)."""
        if self.scheme == "explicit":
            return {}
        weight = kappa if self.scheme == "implicit" else gersh
        self.c = (self.h * weight)[None, :]  # (1, N): c = h * kappa_i or h * G_i
        lin_solve = 0.0 * self.lin if self.scheme == "implicit" else self.lin
        self.a1 = 1.0 + self.c * lin_solve
        self.cb = self.c * self.beta
        self.c_zero = bool((self.c == 0.0).any())
        self.c_pos = self.c > 0.0
        if self.kind == "continuous" and self.gamma == 0.5:
            self.cb2 = self.cb * self.cb
            self.a1x4 = 4.0 * self.a1
        return {name: getattr(self, name) for name in self.PREPARED if hasattr(self, name)}

    def load(self, prepared: dict[str, Any]) -> None:
        self.__dict__.update(prepared)

    # --- phi = a e + psi(e) ---------------------------------------------------------
    def psi_mag(self, r: np.ndarray) -> np.ndarray:
        """psi(r) for r >= 0 (each form is exactly 0.0 at r = 0, as the reference's)."""
        out: np.ndarray
        if self.kind == "continuous":
            out = self.beta * _power(r, self.gamma)
        elif self.kind == "sign":
            out = np.where(r > 0.0, self.beta, 0.0)
        elif self.kind == "linear":
            out = self.beta * r
        else:
            out = self.alpha * _power(r, self.p) + self.beta * _power(r, self.q)
        return out

    def phi(self, x: np.ndarray) -> np.ndarray:
        out = self.lin * x + np.copysign(self.psi_mag(np.abs(x)), x)
        return _zero_to(x, out)

    # --- z + c (lin z + psi(z)) = e -----------------------------------------------
    def solve(self, e: np.ndarray) -> np.ndarray:
        r_e = np.abs(e)
        trivial = r_e == 0.0  # laws: "if r_e == 0.0 or c == 0.0: return e"
        if self.c_zero:
            trivial = trivial | (self.c == 0.0)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore"):
            if self.kind == "linear":
                r = r_e / (self.a1 + self.cb)
            elif self.kind == "sign":
                x = r_e - self.cb
                r = np.where(0.0 > x, 0.0, x) / self.a1  # max(x, 0.0) as Python picks
            elif self.kind == "continuous":
                r = self._solve_power(r_e, ~trivial)
            else:
                r = self._solve_bisect(r_e, ~trivial)
            z = np.copysign(r, e)
        out: np.ndarray = np.where(trivial, e, z) if np.count_nonzero(trivial) else z
        return out

    def _solve_power(self, r_e: np.ndarray, active: np.ndarray) -> np.ndarray:
        """laws._solve_power elementwise on the ``active`` entries (the others are discarded)."""
        a1, cb = self.a1, self.cb
        if self.gamma == 0.5:
            s = 2.0 * r_e / (cb + np.sqrt(self.cb2 + self.a1x4 * r_e))
            root: np.ndarray = s * s
            return root
        gamma = self.gamma
        inv = 1.0 / gamma
        a1_inv = a1 * inv
        first, second = r_e / cb, _power(r_e / a1, gamma)
        s = np.where(second < first, second, first)  # min(first, second), as Python picks
        for _ in range(200):
            f = a1 * _power(s, inv) + cb * s - r_e
            active &= ~(f <= 0.0)
            if not np.count_nonzero(active):
                break
            df = a1_inv * _power(s, inv - 1.0) + cb
            s_new = s - f / df
            active &= s_new < s
            s = np.where(active, np.where(s_new > 0.0, s_new, 0.0), s)
            active &= s != 0.0
        return _power(s, inv)

    def _solve_bisect(self, r_e: np.ndarray, active: np.ndarray) -> np.ndarray:
        """laws._solve_bisect elementwise on f(x) = a1 x + c psi(x) - r_e over [0, r_e / a1]
        for the ``active`` entries (the others are discarded). Entries whose bracket cannot
        shrink any further drop out, so the loop runs on the unfinished ones only."""
        shape = r_e.shape
        def full(a: np.ndarray) -> np.ndarray:
            out: np.ndarray = np.broadcast_to(a, shape)[active]
            return out

        a1, c, r_t, alpha, beta = full(self.a1), full(self.c), r_e[active], full(self.alpha), full(self.beta)
        hi = np.zeros(shape)
        hi_t = r_t / a1
        lo_t = np.zeros(hi_t.shape)
        where = np.flatnonzero(active)
        for _ in range(2200):
            mid = 0.5 * (lo_t + hi_t)
            done = (mid <= lo_t) | (mid >= hi_t)
            if np.count_nonzero(done):
                hi.flat[where[done]] = hi_t[done]
                keep = ~done
                where, mid, lo_t, hi_t, a1, c, r_t, alpha, beta = (
                    a[keep] for a in (where, mid, lo_t, hi_t, a1, c, r_t, alpha, beta))
                if not where.size:
                    break
            psi = alpha * _power(mid, self.p) + beta * _power(mid, self.q)
            below = a1 * mid + c * psi - r_t < 0.0
            lo_t = np.where(below, mid, lo_t)
            hi_t = np.where(below, hi_t, mid)
        if where.size:
            hi.flat[where] = hi_t
        return hi

    def evaluate(self, e: np.ndarray) -> np.ndarray:
        """The feedback w of eq. (6) under the discretisation (see Law.evaluate). A diverging run
        overflows here silently: the tick loop stops it at the first command that is not finite."""
        if self.scheme == "explicit":
            with np.errstate(over="ignore", invalid="ignore"):
                return self.phi(e)
        z = self.solve(e)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if self.scheme == "implicit":
                base = self.lin * e
                psi = _zero_to(z, np.copysign(self.psi_mag(np.abs(z)), z))
                below = self.c * np.abs(psi) > np.abs(e)  # the root lies below the smallest float
                if np.count_nonzero(below):
                    psi = np.where(below, (e - z) / self.c, psi)
                w: np.ndarray = base + psi
                special = (z == 0.0) & self.c_pos
                if np.count_nonzero(special):
                    w = np.where(special, base + e / self.c, w)
                return w
            w = self.phi(z)
            below = self.c * np.abs(w) > np.abs(e)  # as in Law.evaluate
            if np.count_nonzero(below):
                w = np.where(below, (e - z) / self.c, w)
            special = (z == 0.0) & self.c_pos
            out: np.ndarray = np.where(special, e / self.c, w) if np.count_nonzero(special) else w
            return out


# ------------------------------------------------------------------------------ neighbours
@dataclass(frozen=True)
class _Column:
    """Column c of the padded neighbour table: the rows (agents) with more than c
    neighbours (None = all), their c-th neighbour by id (0-based), that edge's index, and
    the position of the directed link row <- neighbour in the delay vector."""

    rows: np.ndarray | None
    nbr: np.ndarray
    edge: np.ndarray
    link: np.ndarray


def neighbour_columns(n: int, edges: tuple[tuple[int, int], ...]) -> list[_Column]:
    lists: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for idx, (a, b) in enumerate(edges):
        lists[a - 1].append((b - 1, idx))
        lists[b - 1].append((a - 1, idx))
    for lst in lists:
        lst.sort()
    cols = []
    for c in range(max((len(x) for x in lists), default=0)):
        rows = [i for i in range(n) if len(lists[i]) > c]
        nbr = np.array([lists[i][c][0] for i in rows], dtype=np.intp)
        edge = np.array([lists[i][c][1] for i in rows], dtype=np.intp)
        # delay.delay_links: 2e is a <- b, 2e + 1 is b <- a for edge e = (a, b), a < b
        link = np.array([2 * e + (0 if i < j else 1) for i, j, e in zip(rows, nbr.tolist(), edge.tolist())], dtype=np.intp)
        cols.append(_Column(None if len(rows) == n else np.array(rows, dtype=np.intp), nbr, edge, link))
    return cols


@dataclass
class _Links:
    """The per-agent weights of one link state."""

    weights: list[np.ndarray]  # per column: a_ij of that column's edge (0.0 if down)
    pinned: np.ndarray  # agents whose leader link is up (0-based)
    pin_w: np.ndarray  # their a_i0, (len(pinned),)
    eta: np.ndarray  # estimated feed-forward gain 1 / (1 + 2 d_i + a_i0) (empty for broadcast)
    law: dict[str, Any]  # LawArrays.prepare of this link state
    full_w: np.ndarray  # the weights of the full columns, concatenated


def _wrap(d: np.ndarray) -> np.ndarray:
    """formation.wrap_angle on an array: (d + pi) % (2 pi) - pi with Python's float %."""
    m: np.ndarray = np.fmod(d + math.pi, TWO_PI)
    neg = m < 0.0
    if np.count_nonzero(neg):
        m = np.where(neg, m + TWO_PI, m)
    wrapped: np.ndarray = m - math.pi  # numpy's stubs type an array minus a float as Any
    return wrapped


# ------------------------------------------------------------------------------ engine
class _VectorRun:
    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        n = sc.n
        self.timeline = TopologyTimeline(sc.topology, n, sc.dt, sc.seed)
        self.columns = neighbour_columns(n, self.timeline.edges)
        # the leading columns that every agent has, gathered in one take per tick
        self.full = [col for col in self.columns if col.rows is None]
        self.partial = self.columns[len(self.full):]
        self.full_nbr = np.concatenate([col.nbr for col in self.full]) if self.full else np.empty(0, dtype=np.intp)
        ne = len(self.timeline.edges)
        self.seg_e = np.array([w for w, _ in self.timeline.seg_weights], dtype=np.float64).reshape(-1, ne)
        self.seg_p = np.array([p for _, p in self.timeline.seg_weights], dtype=np.float64).reshape(-1, n)
        self.law = LawArrays(sc.law.laws(), sc.law.discretisation, sc.dt)
        self.estimated = sc.feedforward == "estimated"

    def links(self, seg: int, edge_up: np.ndarray, pin_up: np.ndarray) -> _Links:
        n = self.sc.n
        w_edge = np.where(edge_up, self.seg_e[seg], 0.0)
        weights = [w_edge[col.edge] for col in self.columns]
        degree = np.zeros(n)
        for col, w in zip(self.columns, weights):
            if col.rows is None:
                degree += w
            else:
                degree[col.rows] += w
        pin = np.where(pin_up & (self.seg_p[seg] > 0.0), self.seg_p[seg], 0.0)
        prepared = self.law.prepare(degree + pin, 2.0 * degree + pin)
        pinned = np.nonzero(pin > 0.0)[0]
        eta = 1.0 / (1.0 + 2.0 * degree + pin) if self.estimated else np.empty(0)
        full_w = np.concatenate(weights[:len(self.full)]) if self.full else np.empty(0)
        return _Links(weights, pinned, pin[pinned], eta, prepared, full_w)

    def run(self, progress: Callable[[int], None] | None, stop: Callable[[], bool] | None = None) -> Trace:
        sc = self.sc
        n, ticks, dt = sc.n, sc.ticks, sc.dt
        fm = sc.formation
        chained = fm.kind == "chained"
        k0s = fm.k0 * fm.turn_sign
        q_chain = 1.0 + fm.k0 * fm.k0
        k0, look = fm.k0, fm.lookahead
        off = np.array(sc.offsets, dtype=np.float64).reshape(n, 2)
        px, py = off[:, 0].copy(), off[:, 1].copy()
        ref = leader_trajectory(sc)
        lead = np.empty((ticks + 1, 2, 2))  # per tick: (c_0, u_0) from the formation's scalar map
        for k in range(ticks + 1):
            row = ref[k]
            lead[k] = fm.leader((row[0], row[1], row[2]), (row[3], row[4]))

        poses = np.empty((ticks + 1, n, 3))
        poses[0] = initial_poses(sc)
        commanded = np.empty((ticks, n, 2))
        applied = np.empty((ticks, n, 2))
        edge_up = np.empty((ticks, len(self.timeline.edges)), dtype=bool)
        pin_up = np.empty((ticks, n), dtype=bool)
        events: list[dict[str, Any]] = []
        alive = np.ones(n, dtype=bool)
        previous = np.zeros((n, 2))
        limits, limited = sc.limits, sc.limits.active
        law = self.law
        columns = self.columns
        partial, full_nbr, n_full = self.partial, self.full_nbr, len(self.full)
        hats = np.zeros((2, n))
        coords = np.empty((2, n))
        x, y, th = (np.ascontiguousarray(poses[0, :, c]) for c in range(3))
        delayed = self.timeline.delay is not None
        delay = np.empty((ticks, 2 * len(self.timeline.edges) + n), dtype=np.int64) if delayed else None
        depth = self.timeline.delay.model.max_ticks + 1 if self.timeline.delay is not None else 1
        past_coords = np.empty((depth, 2, n)) if delayed else None  # tick t in slot t % depth
        past_hats = np.empty((depth, 2, n)) if delayed and self.estimated else None
        block_len = max(1, min(ticks, BLOCK_DRAWS // max(1, len(self.timeline.edges) + n)))
        block: LinkBlock | None = None
        links: _Links | None = None
        cache: dict[bytes, _Links] = {}  # link states seen before (loss revisits the same few)
        changes: dict[int, dict[str, Any]] = {}
        for k in range(ticks):
            if stop is not None and stop():
                return Trace(dt=dt, poses=poses[:k + 1], commanded=commanded[:k], applied=applied[:k], leader=ref[:k + 1],
                             edge_up=edge_up[:k], pin_up=pin_up[:k], events=events)
            r = 0 if block is None else k - block.start
            if block is None or r >= len(block.segment):
                block = self.timeline.advance_many(min(block_len, ticks - k))
                edge_up[k:k + len(block.segment)] = block.edge_up
                pin_up[k:k + len(block.segment)] = block.pin_up
                if delay is not None and block.delay is not None:
                    delay[k:k + len(block.segment)] = block.delay
                changes = {ch["k"]: ch for ch in block.changes}
                r = 0
            if k in changes:
                events.append(changes[k])
            seg = int(block.segment[r])
            row_e, row_p = block.edge_up[r], block.pin_up[r]
            if links is None or block.changed[r]:
                key = seg.to_bytes(4, "little") + row_e.tobytes() + row_p.tobytes()
                links = cache.get(key)
                if links is None:
                    if len(cache) >= LINK_CACHE:
                        cache.clear()
                    links = cache[key] = self.links(seg, row_e, row_p)
                else:
                    law.load(links.law)
            c0, u0 = lead[k, 0], lead[k, 1]

            # formation coordinates of every agent (formation.FormationMode.coords)
            ct, st = np.cos(th), np.sin(th)
            if chained:
                bx, by = x - px, y - py
                xi3 = bx * st - by * ct
                xi2 = bx * ct + by * st + k0s * xi3
                coords[0] = th
                coords[1] = xi2
            else:
                coords[0] = x + look * ct - px
                coords[1] = y + look * st - py

            # e_i: neighbours in id order, then the leader (FollowerController.step)
            e = np.zeros((2, n))
            if past_coords is not None and delay is not None:  # neighbours and leader heard with delay
                seen = np.maximum(k - delay[k], 0) % depth  # per directed link: the slot of the tick its message is from
                past_coords[k % depth] = coords
                if past_hats is not None:
                    past_hats[k % depth] = hats
                pinned = links.pinned
                e, u0_seen = self._delayed_errors(coords, past_coords, seen, delay[k], links, lead, k, chained)
            elif n_full:
                d = np.tile(coords, n_full) - np.take(coords, full_nbr, axis=1)  # (2, n_full * N): c_i - c_j
                if chained:
                    d[0] = _wrap(d[0])
                terms = links.full_w * d
                for c in range(n_full):
                    e += terms[:, c * n:(c + 1) * n]
            if past_coords is None:
                for col, w in zip(partial, links.weights[n_full:]):
                    assert col.rows is not None  # partial columns list their rows
                    d = np.take(coords, col.rows, axis=1) - np.take(coords, col.nbr, axis=1)
                    if chained:
                        d[0] = _wrap(d[0])
                    e[:, col.rows] += w * d
                pinned = links.pinned
                if pinned.size:
                    d = np.take(coords, pinned, axis=1) - c0[:, None]
                    if chained:
                        d[0] = _wrap(d[0])
                    e[:, pinned] += links.pin_w * d

            wfb = law.evaluate(e)
            if self.estimated:
                acc = np.zeros((2, n))
                for col, w in zip(columns, links.weights):
                    if past_hats is not None:
                        rows = slice(None) if col.rows is None else col.rows
                        theirs = past_hats[seen[col.link], :, col.nbr].T  # neighbour j's estimate of the tick i hears
                        acc[:, rows] += w * (hats[:, rows] - theirs)
                    elif col.rows is None:
                        acc += w * (hats - np.take(hats, col.nbr, axis=1))
                    else:
                        acc[:, col.rows] += w * (np.take(hats, col.rows, axis=1) - np.take(hats, col.nbr, axis=1))
                hats = hats - links.eta * acc
                if pinned.size:
                    hats[:, pinned] = u0[:, None] if past_coords is None else u0_seen
                ua, ub = hats[0] - wfb[0], hats[1] - wfb[1]
            else:
                ua, ub = u0[0] - wfb[0], u0[1] - wfb[1]

            # (u1, u2) -> (v, omega) (formation.FormationMode.to_unicycle)
            cmd = commanded[k]
            if chained:
                cmd[:, 0] = ub + q_chain * ua * xi3 - k0 * np.abs(ua) * xi2
                cmd[:, 1] = ua
            else:
                cmd[:, 0] = ct * ua + st * ub
                cmd[:, 1] = (-st * ua + ct * ub) / look
            if not np.isfinite(cmd).all():
                bad = int(np.nonzero(~np.isfinite(cmd).all(axis=1))[0][0]) + 1
                raise Diverged(k, dt, f"robot {bad}'s command is not finite")
            if limited:
                app, clipped = world_apply(cmd, previous, alive, limits, dt)
                for idx in np.nonzero(clipped)[0]:
                    events.append({"k": k, "type": "clip", "robot": int(idx) + 1})
            else:
                nan = np.isnan(cmd)
                app = np.where(nan, 0.0, cmd) if np.count_nonzero(nan) else cmd
            applied[k] = app
            previous = applied[k]
            poses[k + 1] = step_unicycles(poses[k], app, dt, trig=(ct, st))
            x, y, th = (np.ascontiguousarray(poses[k + 1, :, c]) for c in range(3))
            if progress is not None:
                progress(k + 1)
        return Trace(dt=dt, poses=poses, commanded=commanded, applied=applied, leader=ref, edge_up=edge_up,
                     pin_up=pin_up, events=events, delay=delay)

    def _delayed_errors(self, coords: np.ndarray, past_coords: np.ndarray, seen: np.ndarray, delay_row: np.ndarray,
                        links: _Links, lead: np.ndarray, k: int, chained: bool) -> tuple[np.ndarray, np.ndarray]:
        """e_i of eq. (6) with delayed neighbours and leader: c_i(k) - c_j(k - d_ij(k)) in id order,
        then c_i(k) - c_0(k - d_i0(k)); and u_0 of the reference each pinned agent hears.
        ``seen``: per directed link, the ring slot of the tick its message is from."""
        n = self.sc.n
        e = np.zeros((2, n))
        for col, w in zip(self.columns, links.weights):
            rows = slice(None) if col.rows is None else col.rows
            d = coords[:, rows] - past_coords[seen[col.link], :, col.nbr].T
            if chained:
                d[0] = _wrap(d[0])
            e[:, rows] += w * d
        pinned = links.pinned
        heard = np.maximum(k - delay_row[2 * len(self.timeline.edges) + pinned], 0)  # tick of the reference each pinned agent uses
        if pinned.size:
            d = np.take(coords, pinned, axis=1) - lead[heard, 0].T
            if chained:
                d[0] = _wrap(d[0])
            e[:, pinned] += links.pin_w * d
        return e, lead[heard, 1].T


def run_vectorized(sc: Scenario, progress: Callable[[int], None] | None = None, stop: Callable[[], bool] | None = None) -> Trace:
    """The in-process run of ``sc`` with all agents evaluated at once per tick.

    ``progress`` and ``stop`` as for :func:`engine.run_inproc`. Raises
    :class:`VectorizedUnsupported` (naming the reason) for what it cannot reproduce.
    """
    check_supported(sc)
    return _VectorRun(sc).run(progress, stop)
