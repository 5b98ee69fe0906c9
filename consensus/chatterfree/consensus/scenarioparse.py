"""The sections of a scenario's TOML, each read and checked into its part of the model.

Every function takes a :class:`~.scenarioreader.Reader` of the top-level table (or of its
section) and raises :class:`~.scenarioparts.ScenarioError` naming the file and the key;
:func:`~chatterfree.consensus.scenario.parse_scenario` calls them in the order of this module.
A ``[law] kind = "python"`` section imports the user's class (:mod:`.userlaw`).
"""

from __future__ import annotations

import math
import tomllib
from types import EllipsisType
from typing import Any

from . import scenarioparts as parts
from .agent import FEEDFORWARD
from .delay import DELAY_MODELS, MAX_DELAY_TICKS, DelayModel, history_too_large
from .formation import FORMATIONS, FormationMode
from .graph import GraphError, validate_edges, validate_pins
from .kinematics import Limits
from .laws import DISCRETISATIONS, LAWS, LawError
from .scenarioparts import LEADER_KINDS, USER_DISCRETISATIONS, USER_LAW, Analysis, LawSpec, LeaderSpec, Obstacle, Robot, ScenarioError
from .scenarioreader import Reader, suggest
from .topology import EVENT_OP_ALIASES, EVENT_OPS, LOSS_MODELS, GraphSpec, LinkEvent, LossModel, Segment, TopologySpec
from .userlaw import UserLawError, load_user_law


def toml_table(text: str, src: str) -> dict[str, Any]:
    """The top-level table of ``text`` (at most MAX_TEXT_BYTES, valid TOML)."""
    if len(text) > parts.MAX_TEXT_BYTES:
        raise ScenarioError(f"{src}: {len(text)} bytes: a scenario is at most {parts.MAX_TEXT_BYTES} bytes")
    try:
        return tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as exc:
        raise ScenarioError(f"{src}: not valid TOML: {type(exc).__name__ if isinstance(exc, RecursionError) else exc}") from None


def read_toml(text: str, src: str) -> Reader:
    """A reader of the top-level table of ``text``."""
    return Reader(toml_table(text, src), "", src)


def timing(top: Reader) -> tuple[float, float, int]:
    """``dt``, ``duration`` (at most MAX_TICKS ticks) and ``seed``."""
    dt = top.number("dt", positive=True)
    duration = top.number("duration", positive=True)
    if duration < dt:
        raise top.fail("duration", f"a duration >= dt ({dt})", duration)
    if duration / dt > parts.MAX_TICKS:
        raise top.fail("duration", f"at most {parts.MAX_TICKS:.0e} ticks (duration / dt = {duration / dt:.3g})", duration)
    seed = top.integer("seed", 0)
    if not 0 <= seed < 2**63:
        raise top.fail("seed", "an integer in [0, 2^63)", seed)
    return dt, duration, seed


def robots(top: Reader, dt: float, duration: float) -> tuple[Robot, ...]:
    """``[[robots]]``: numbered 1..n in the order listed, at most MAX_ROBOTS and MAX_ROBOT_TICKS."""
    robot_tables = top.tables("robots", required=True)
    if not robot_tables:
        raise top.fail("robots", "at least one robot")
    if len(robot_tables) > parts.MAX_ROBOTS:
        raise top.fail("robots", f"at most {parts.MAX_ROBOTS} robots", len(robot_tables))
    if len(robot_tables) * duration / dt > parts.MAX_ROBOT_TICKS:
        raise top.fail("duration", f"at most {parts.MAX_ROBOT_TICKS:.0e} robot-ticks (robots x duration / dt = "
                                   f"{len(robot_tables) * duration / dt:.3g}; a shorter run or a larger dt)", duration)
    out = []
    for idx, rt in enumerate(robot_tables, start=1):
        rid = rt.integer("id", idx)
        if rid != idx:
            raise rt.fail("id", f"{idx} (robots are numbered 1..n in the order listed)", rid)
        pose = rt.vector("pose", 3)
        offset = rt.vector("offset", 2)
        pin = rt.number("pin", 0.0, nonneg=True)
        rt.done()
        out.append(Robot(idx, pose, offset, pin))
    return tuple(out)


def graph(top: Reader, robots: tuple[Robot, ...]) -> GraphSpec:
    """``[graph] edges``, pinned as the robots say."""
    gr = top.table("graph", required=True)
    base = GraphSpec(_edges(gr, "edges", len(robots)), tuple(r.pin for r in robots))
    gr.done()
    return base


def _edges(r: Reader, key: str, n: int) -> tuple[tuple[int, int, float], ...]:
    raw = r.raw(key)
    if not isinstance(raw, list):
        raise r.fail(key, "a list of [i, j] or [i, j, weight]", raw)
    if len(raw) > parts.MAX_EDGES:
        raise r.fail(key, f"at most {parts.MAX_EDGES} edges", len(raw))
    out = []
    for e in raw:
        ok = isinstance(e, list) and len(e) in (2, 3)
        ok = ok and all(isinstance(x, int) and not isinstance(x, bool) for x in e[:2])
        if ok and len(e) == 3:
            ok = isinstance(e[2], (int, float)) and not isinstance(e[2], bool)
        if not ok:
            raise r.fail(key, "a list of [i, j] or [i, j, weight] with integer robot ids", e)
        if len(e) == 3 and math.isfinite(e[2]) and abs(e[2]) > parts.MAX_MAGNITUDE:
            raise r.fail(key, f"edge weights of magnitude at most {parts.MAX_MAGNITUDE:g}", e)
        out.append((int(e[0]), int(e[1]), float(e[2]) if len(e) == 3 else 1.0))
    try:
        validate_edges(n, out)
    except GraphError as exc:
        raise ScenarioError(f"{r.src}: {r.full_key(key)}: {exc}") from None
    return tuple(out)


def _pins(r: Reader, key: str, n: int, default_pins: tuple[float, ...]) -> tuple[float, ...]:
    """pins = [[robot, weight], ...] (robots not listed are unpinned)."""
    if not r.has(key):
        r.used.add(key)
        return default_pins
    raw = r.raw(key)
    pins = [0.0] * n
    if not isinstance(raw, list):
        raise r.fail(key, "a list of [robot, weight]", raw)
    for e in raw:
        ok = isinstance(e, list) and len(e) == 2 and isinstance(e[0], int) and not isinstance(e[0], bool)
        ok = ok and isinstance(e[1], (int, float)) and not isinstance(e[1], bool)
        if not ok:
            raise r.fail(key, "a list of [robot, weight]", e)
        if not 1 <= e[0] <= n:
            raise r.fail(key, f"robot ids in 1..{n}", e[0])
        pins[e[0] - 1] = float(e[1])
    try:
        validate_pins(n, pins)
    except GraphError as exc:
        raise ScenarioError(f"{r.src}: {r.full_key(key)}: {exc}") from None
    return tuple(pins)


def topology(top: Reader, n: int, base: GraphSpec, duration: float, dt: float) -> TopologySpec:
    """``[topology]``: the graph over time (segments or switching), link loss, link events, delays."""
    t = top.table("topology")
    segments = [Segment(0.0, base)]
    dwell = None
    cycle = 1
    has_sched = t.has("segments")
    has_switch = t.has("switching")
    if has_sched and has_switch:
        raise t.fail("switching", "either segments or switching, not both")
    if has_sched:
        segments = _segments(t, n, base)
    if has_switch:
        dwell, graphs = _switching(t.table("switching"), n, base, dt)
        cycle = len(graphs)
        count = int(math.ceil(duration / dwell - 1e-9))
        segments = [Segment(idx * dwell, graphs[idx % cycle]) for idx in range(max(count, 1))]
    loss = _loss(t.table("loss")) if t.has("loss") else LossModel()
    events = [_event(ev, n) for ev in t.tables("events")]
    delay = _delay(t.table("delay"), n, segments) if t.has("delay") else None
    t.done()
    return TopologySpec(tuple(segments), dwell, cycle, loss, tuple(events), delay)


def _segments(t: Reader, n: int, base: GraphSpec) -> list[Segment]:
    """``[[topology.segments]]``: graphs from given times on (one from 0 replaces the base graph)."""
    segments = [Segment(0.0, base)]
    for s in t.tables("segments"):
        start = s.number("from", nonneg=True)
        edges = _edges(s, "edges", n)
        pins = _pins(s, "pins", n, base.pins)
        s.done()
        if start == 0.0:
            segments[0] = Segment(0.0, GraphSpec(edges, pins))
        else:
            if start <= segments[-1].start:
                raise s.fail("from", f"a time after the previous segment ({segments[-1].start} s)", start)
            segments.append(Segment(start, GraphSpec(edges, pins)))
    return segments


def _switching(sw: Reader, n: int, base: GraphSpec, dt: float) -> tuple[float, list[GraphSpec]]:
    """``[topology.switching]``: the dwell time and the graphs it cycles through."""
    dwell = sw.number("dwell", positive=True)
    if dwell < dt:
        raise sw.fail("dwell", f"a dwell >= dt ({dt})", dwell)
    graphs = []
    for g in sw.tables("graphs", required=True):
        graphs.append(GraphSpec(_edges(g, "edges", n), _pins(g, "pins", n, base.pins)))
        g.done()
    sw.done()
    if not graphs:
        raise sw.fail("graphs", "at least one graph")
    return dwell, graphs


def _loss(lr: Reader) -> LossModel:
    """``[topology.loss]``: Bernoulli or Gilbert-Elliott link loss."""
    kind = lr.string("model", choices=LOSS_MODELS)
    loss = LossModel()
    if kind == "bernoulli":
        loss = LossModel(kind, p=_prob(lr, "p"), leader_links=lr.boolean("leader_links", True))
    elif kind == "gilbert-elliott":
        loss = LossModel(
            kind,
            p_good_to_bad=_prob(lr, "p_good_to_bad"),
            p_bad_to_good=_prob(lr, "p_bad_to_good"),
            loss_good=_prob(lr, "loss_good", 0.0),
            loss_bad=_prob(lr, "loss_bad", 1.0),
            leader_links=lr.boolean("leader_links", True),
        )
    lr.done()
    return loss


def _event(ev: Reader, n: int) -> LinkEvent:
    """One ``[[topology.events]]``: an edge dropped, or a robot isolated, from a time (until another)."""
    op = ev.string("op", choices=EVENT_OPS[:3] + tuple(EVENT_OP_ALIASES))
    op = EVENT_OP_ALIASES.get(op, op)
    start = ev.number("from", nonneg=True)
    end = ev.number("until", None)
    if end is not None and end <= start:
        raise ev.fail("until", f"a time after from = {start}", end)
    edge = robot = None
    if op == "drop":
        e = ev.raw("edge")
        if not (isinstance(e, list) and len(e) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in e)):
            raise ev.fail("edge", "[i, j]", e)
        for x in e:
            if not 1 <= x <= n:
                raise ev.fail("edge", f"robot ids in 1..{n}", e)
        edge = (e[0], e[1])
    else:
        robot = ev.integer("robot")
        if not 1 <= robot <= n:
            raise ev.fail("robot", f"a robot id in 1..{n}", robot)
    ev.done()
    return LinkEvent(op, start, end, edge, robot)


def _ticks(r: Reader, key: str, default: Any = ...) -> int:
    """A delay: an integer number of ticks in 0..MAX_DELAY_TICKS."""
    v = r.raw(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise r.fail(key, "an integer number of ticks", v)
    if not 0 <= v <= MAX_DELAY_TICKS:
        raise r.fail(key, f"a number of ticks in 0..{MAX_DELAY_TICKS}", v)
    return v


def _delay(r: Reader, n: int, segments: list[Segment]) -> DelayModel:
    """``[topology.delay]``: the model, the leader links' delay, and fixed single links."""
    kind = r.string("model", choices=DELAY_MODELS)
    params: dict[str, Any] = {"leader": _ticks(r, "leader", 0)}
    if kind == "fixed":
        params["ticks"] = _ticks(r, "ticks", 0)
    elif kind == "uniform":
        params.update(low=_ticks(r, "min"), high=_ticks(r, "max"))
        if params["high"] < params["low"]:
            raise r.fail("max", f"a number of ticks >= min ({params['low']})", params["high"])
    else:
        params.update(good=_ticks(r, "good", 0), bad=_ticks(r, "bad"), p_good_to_bad=_prob(r, "p_good_to_bad"),
                      p_bad_to_good=_prob(r, "p_bad_to_good"))
    edges = {(min(i, j), max(i, j)) for seg in segments for i, j, _w in seg.graph.edges}
    links: dict[tuple[int, int], int] = {}
    for lr in r.tables("links"):
        to, frm = lr.integer("to"), lr.integer("from")
        if not 1 <= to <= n:
            raise lr.fail("to", f"a robot id in 1..{n}", to)
        if frm != 0 and (min(to, frm), max(to, frm)) not in edges:
            raise lr.fail("from", f"a neighbour of robot {to} in the scenario's graph, or 0 for the leader link", frm)
        if (to, frm) in links:
            raise lr.fail("from", f"each link once ({to} <- {frm} is given twice)", frm)
        links[(to, frm)] = _ticks(lr, "ticks")
        lr.done()
    r.done()
    model = DelayModel(kind, links=tuple((to, frm, d) for (to, frm), d in sorted(links.items())), **params)
    too_large = history_too_large(model.max_ticks, n, parts.MAX_ROBOT_TICKS)
    if too_large is not None:
        raise ScenarioError(f"{r.src}: {r.where}: {too_large}")
    return model


def _prob(r: Reader, key: str, default: float | EllipsisType = ...) -> float:
    v = r.number(key, default)
    if not 0.0 <= v <= 1.0:
        raise r.fail(key, "a probability in [0, 1]", v)
    return v


def leader(r: Reader) -> LeaderSpec:
    kind = r.string("kind", choices=LEADER_KINDS)
    params: dict[str, Any] = {}
    for key in sorted(set(r.data) - {"kind"}):
        if key in ("center", "start", "goal"):
            params[key] = r.vector(key, 2)
        elif key == "points":
            raw = r.raw(key)
            if not isinstance(raw, list) or len(raw) < 2:
                raise r.fail(key, "a list of at least two [x, y] points", raw)
            pts = []
            for p in raw:
                if not (isinstance(p, list) and len(p) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in p)):
                    raise r.fail(key, "points as [x, y] with finite numbers", p)
                pts.append((float(p[0]), float(p[1])))
            params[key] = tuple(pts)
        else:
            params[key] = r.number(key)
    allowed = {
        "circle": {"radius", "omega", "center", "phase"},
        "figure8": {"a", "b", "omega", "center"},
        "waypoints": {"points", "speed", "turn_rate"},
        "straight": {"start", "heading", "speed"},
        "apf": {"start", "heading", "goal", "v_max", "omega_max", "k_att", "k_rep", "influence", "goal_tol", "heading_gain",
                "k_tan", "slow_radius"},
    }[kind]
    required = {
        "circle": {"radius", "omega"},
        "figure8": {"a", "b", "omega"},
        "waypoints": {"points", "speed"},
        "straight": {"speed"},
        "apf": {"start", "goal"},
    }[kind]
    for key in params:
        if key not in allowed:
            raise ScenarioError(f"{r.src}: {r.full_key(key)}: unknown key for leader kind {kind!r}{suggest(key, allowed)}")
    for key in required:
        if key not in params:
            raise ScenarioError(f"{r.src}: {r.full_key(key)}: missing (required for leader kind {kind!r})")
    if params.get("k_tan", 0.0) < 0:
        raise r.fail("k_tan", "a number >= 0", params["k_tan"])
    for key in ("radius", "speed", "a", "b", "turn_rate", "v_max", "omega_max", "influence", "goal_tol", "slow_radius"):
        if key in params and not params[key] > 0:
            raise r.fail(key, "a number > 0", params[key])
    if kind in ("circle", "figure8") and params["omega"] == 0:
        raise r.fail("omega", "a non-zero angular rate", 0.0)
    return LeaderSpec(kind, tuple(sorted(params.items())))


def _user_law(lr: Reader, search: tuple[str, ...]) -> LawSpec:
    """``[law] kind = "python"``: import the entry and check its protocol now, before any run."""
    entry = lr.string("entry")
    pr = lr.table("params")
    params: dict[str, Any] = {}
    for key in sorted(pr.data):
        val = pr.raw(key)
        if isinstance(val, bool) or isinstance(val, str):
            params[key] = val
        elif isinstance(val, (int, float)):
            params[key] = pr.number(key)
        elif isinstance(val, list):
            params[key] = pr.vector(key, None)
        else:
            raise pr.fail(key, "a number, string, boolean or array of numbers", val)
    pr.done()
    disc = lr.string("discretisation", "implicit-network", choices=USER_DISCRETISATIONS)
    lr.done()
    try:
        user = load_user_law(entry, params, search=search)
    except UserLawError as exc:
        raise ScenarioError(f"{lr.src}: {lr.full_key('entry')}: {exc}") from None
    # gains and exponents belong to the class: the built-in fields stay zero and are not reported
    return LawSpec(USER_LAW, disc, 0.0, 0.0, 0.0, (0.0, 0.0), (0.0, 0.0), user)


def formation(top: Reader) -> tuple[FormationMode, str]:
    """``[formation]``: the mode (its turning sign is fixed later, from the leader) and the feedforward."""
    fr = top.table("formation")
    kind = fr.string("kind", "chained", choices=FORMATIONS)
    k0 = fr.number("k0", 1.0, positive=True)
    lookahead = fr.number("lookahead", 0.2, positive=True)
    feedforward = fr.string("feedforward", "broadcast", choices=FEEDFORWARD)
    fr.done()
    return FormationMode(kind=kind, k0=k0, turn_sign=1.0, lookahead=lookahead), feedforward


def law(top: Reader, search: tuple[str, ...]) -> LawSpec:
    """``[law]``: a built-in law with its gains (checked by making it), or a user class."""
    lr = top.table("law", required=True)
    lkind = lr.string("kind", "continuous", choices=LAWS + (USER_LAW,))
    if lkind == USER_LAW:
        return _user_law(lr, search)
    disc = lr.string("discretisation", "implicit-network", choices=DISCRETISATIONS)
    gamma = lr.number("gamma", 0.5)
    p = lr.number("p", 1.5)
    q = lr.number("q", 0.5)
    chans = []
    for ch in ("u1", "u2"):
        c = lr.table(ch, required=True)
        chans.append((c.number("alpha"), c.number("beta")))
        c.done()
    lr.done()
    spec = LawSpec(lkind, disc, gamma, p, q, chans[0], chans[1])
    try:
        spec.laws()
    except LawError as exc:
        raise ScenarioError(f"{top.src}: law: {exc}") from None
    return spec


def limits(top: Reader) -> Limits:
    lim = top.table("limits")
    out = Limits(
        v_max=lim.number("v_max", None, positive=True),
        omega_max=lim.number("omega_max", None, positive=True),
        accel_max=lim.number("accel_max", None, positive=True),
        alpha_max=lim.number("alpha_max", None, positive=True),
    )
    lim.done()
    return out


def obstacles(top: Reader) -> tuple[Obstacle, ...]:
    out = []
    for ot in top.tables("obstacles"):
        out.append(Obstacle(ot.vector("center", 2), ot.number("radius", positive=True)))
        ot.done()
    return tuple(out)


def analysis(top: Reader) -> Analysis:
    ar = top.table("analysis")
    out = Analysis(
        settle_tol=ar.number("settle_tol", 0.05, positive=True),
        steady_fraction=ar.number("steady_fraction", 1.0 / 3.0, positive=True),
        rho=ar.number("rho", 0.0, nonneg=True),
        paper_k=ar.number("paper_k", 1.0, positive=True),
        target_settle=ar.number("target_settle", 7.0, positive=True),
        v_plausible=ar.number("v_plausible", Analysis.v_plausible, positive=True),
        omega_plausible=ar.number("omega_plausible", Analysis.omega_plausible, positive=True),
    )
    if out.steady_fraction > 1.0:
        raise ar.fail("steady_fraction", "a fraction in (0, 1]", out.steady_fraction)
    ar.done()
    return out
