"""What ``chatterfree gains`` prints: spectrum of M, eq. (24) alpha_min, eq. (25) beta for a
target settling time, the predicted settling times (the paper's eq. 23 and the bound, both of
the continuous-time loop) and the sampled run's tail rate (seconds per decade of disagreement
near zero, at the scenario's dt and discretisation)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from .engine import initial_poses
from .gains import alpha_min, beta_for_bound, bound_settling_time, paper_beta, paper_settling_time
from .graph import analyse, m_matrix
from .references import leader_trajectory
from .summary import consensus_disagreement, sampled_tail
from .topology import connectivity_report

if TYPE_CHECKING:
    from .scenario import Scenario


def gains_report(sc: Scenario, settle: float | None = None) -> dict[str, Any]:
    target = settle if settle is not None else sc.analysis.target_settle
    m = m_matrix(sc.n, sc.base_edges, sc.base_pins)
    rep = analyse(sc.n, list(sc.base_edges), list(sc.base_pins))
    eig = np.array(rep.eigenvalues)
    leader = leader_trajectory(sc)
    xi0 = consensus_disagreement(sc, initial_poses(sc), leader[0])
    tail = sampled_tail(sc, leader[:, 4])
    k = sc.analysis.paper_k
    channels: dict[str, dict[str, Any]] = {}
    builtin = sc.law.builtin  # a user law's gains are its own: no eq. 23-25 figures for it
    for col, (ch, (alpha, beta)) in enumerate((("u1", sc.law.u1), ("u2", sc.law.u2))):
        x = xi0[:, col]
        pd = rep.lambda_min > 0 and builtin
        channels[ch] = {
            "alpha": alpha if builtin else None,
            "beta": beta if builtin else None,
            "alpha_min_eq24": alpha_min(sc.analysis.rho, eig) if pd else None,
            "beta_eq25_for_target": paper_beta(target, m, x, k) if pd else None,
            "beta_bound_for_target": beta_for_bound(target, sc.law.kind, alpha, sc.law.gamma, m, x, sc.law.p, sc.law.q) if pd else None,
            "t_s_paper_eq23": paper_settling_time(beta, m, x, k) if pd else None,
            "t_s_bound": bound_settling_time(sc.law.kind, alpha, beta, sc.law.gamma, m, x, sc.law.p, sc.law.q) if pd else None,
            "sampled_tail_rate_per_s": tail[ch]["rate_per_s"],
            "sampled_tail_decade_s": tail[ch]["decade_s"],
            "initial_disagreement": [float(v) for v in x],
        }
    return {
        "scenario": sc.name,
        "law": sc.law.kind if builtin else f"python ({sc.law.user.entry})" if sc.law.user else sc.law.kind,
        "gamma": sc.law.gamma if builtin else None,
        "rho": sc.analysis.rho,
        "paper_K": k,
        "target_settle": target,
        "dt": sc.dt,
        "discretisation": sc.law.discretisation,
        "eig_M": [float(v) for v in eig],
        "positive_definite": rep.positive_definite,
        "reason": rep.reason,
        "channels": channels,
        "connectivity": connectivity_report(sc.topology, sc.n, sc.duration),
    }


def _f(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4g}"


def format_gains_report(r: dict[str, Any]) -> str:
    lines = [
        f"scenario {r['scenario']}: law {r['law']}, gamma = {_f(r['gamma'])}, rho = {r['rho']}, paper K = {r['paper_K']}",
        "eig(M) = " + ", ".join(f"{v:.3f}" for v in r["eig_M"]) + ("" if r["positive_definite"] else "   (M is NOT positive definite)"),
    ]
    if r["reason"]:
        lines.append(f"warning: {r['reason']}")
    lines.append(f"target settling time T = {r['target_settle']:g} s")
    for ch, c in r["channels"].items():
        lines.append(
            f"  {ch}: alpha = {_f(c['alpha'])} (eq. 24 alpha_min = {_f(c['alpha_min_eq24'])}), beta = {_f(c['beta'])}; "
            f"beta for T: eq. 25 {_f(c['beta_eq25_for_target'])}, bound {_f(c['beta_bound_for_target'])}; "
            f"predicted t_s: eq. 23 {_f(c['t_s_paper_eq23'])} s, bound {_f(c['t_s_bound'])} s; "
            f"sampled tail {_f(c['sampled_tail_decade_s'])} s per decade"
        )
    con = r["connectivity"]
    for seg in con["segments"]:
        un = seg["unreachable"]
        lines.append(
            f"  segment {seg['segment']} from {seg['from_s']:g} s: M {'positive definite' if seg['positive_definite'] else 'NOT positive definite'}"
            + (f"; unreachable from leader: {', '.join(map(str, un))}" if un else "")
        )
    if "switching" in con:
        sw = con["switching"]
        lines.append(
            f"  switching every {sw['dwell_s']:g} s over {sw['graphs_per_cycle']} graphs: union over each cycle "
            + ("connected and pinned in every cycle" if sw["jointly_connected_every_cycle"] else "NOT jointly connected in some cycle")
        )
    lines.append("(eq. 23 uses the paper's N_K read as N*K; eq. 23 and the bound are of the continuous-time loop in the "
                 "consensus coordinates; a sampled run converges linearly near zero instead: the sampled tail, at "
                 f"dt = {r['dt']:g} s and {r['discretisation']}, is the time each decade of disagreement takes there; see docs/paper.md)")
    return "\n".join(lines)
