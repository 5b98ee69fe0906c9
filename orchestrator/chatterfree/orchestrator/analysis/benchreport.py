"""``chatterfree bench``'s report: the machine, the markdown tables of bench.md, and bench.png."""

from __future__ import annotations

import os
import platform
from pathlib import Path

from .benchcosim import BIG_DURATION, _fmt


def machine_info() -> dict:
    model = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    from importlib import metadata

    try:
        zver = metadata.version("eclipse-zenoh")
    except metadata.PackageNotFoundError:
        zver = "?"
    return {"nproc": os.cpu_count(), "cpu_model": model, "python": platform.python_version(),
            "zenoh": zver, "loadavg_at_start": load}


def _load(pair) -> str:
    return "–" if not pair else f"{pair[0]:.1f} → {pair[1]:.1f}"


def markdown(res: dict) -> str:
    fl = res["floor"]
    two, three = fl["two_process"], fl["three_process"]
    m = res["machine"]
    lines = [
        f"Machine: {m['nproc']} CPUs, {m['cpu_model']}; Python {m['python']}, zenoh {m['zenoh']}; "
        f"load average (1, 5, 15 min) at start {_loadtuple(m['loadavg_at_start'])}, at end {_loadtuple(res.get('loadavg_at_end'))}",
        f"Command: `{res['command']}` ({res.get('bench_wall_s', 0):.0f} s)",
        "",
        f"Round trip (Zenoh put and echo, {fl['payload_bytes']}-byte msgpack state message, TCP loopback):",
        "",
        "| path | n | median µs | p99 µs |",
        "|---|---|---|---|",
        f"| router <-> client (2 processes): the RTT | {two['n']} | {two['median_us']:.0f} | {two['p99_us']:.0f} |",
        f"| client -> router -> client -> router -> client (3 processes) | {three['n']} | {three['median_us']:.0f} | {three['p99_us']:.0f} |",
        "",
        f"Lockstep rates (ring, robot 1 pinned, circle leader, chained; {res['cosim_duration_s']:g} s at dt = 0.01; "
        f"co-simulation: median of {res['repeats']} runs). **floor** is the bare lockstep of `analysis/floor.py` "
        "(world + N followers + leader on zenoh-python, real message sizes, no law, validation or recording), "
        "measured in this run; × floor = co-sim ticks/s / floor ticks/s of the same N; period / RTT = tick "
        "period / 2-process median RTT. Load is the 1-minute load average before → after each measurement.",
        "",
        "| N | run | ticks/s | tick period ms | × floor | period / RTT | missed controls | CPU µs per agent per tick "
        "| world CPU µs/tick | recorder CPU µs/tick | recording cost | load |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    by = {(r["n"], r["record"]): r for r in res["cosim"]}
    floor_rows = {r["n"]: r for r in res.get("lockstep_floor", [])}
    for n in sorted({r["n"] for r in res["cosim"]} | set(floor_rows)):
        f = floor_rows.get(n)
        if f is not None:
            tps = f.get("ticks_per_s")
            note = "" if tps else f" ({f.get('error', 'failed')})"
            resent = f" ({f['clock_resends_timed']} stalls resent)" if f.get("clock_resends_timed") else ""
            lines.append(f"| {n} | **floor**{note}{resent} | {_fmt(tps)} | {_fmt(None if not tps else 1e3 / tps, '.2f')} | 1.00 | "
                         f"{_fmt(f.get('period_over_rtt'), '.1f')} | – | – | – | – | | {_load(f.get('loadavg_1min'))} |")
        for record in (False, True):
            r = by.get((n, record))
            if r is None:
                continue
            tps = r["ticks_per_s"]
            cost = ""
            if record:
                base = by.get((n, False), {}).get("ticks_per_s")
                if base and tps:
                    cost = f"{(1 - tps / base) * 100:+.0f} %"
            loads = r.get("loadavg_1min") or []
            load = _load((min(a for a, _ in loads), max(b for _, b in loads))) if loads else "–"
            lines.append(
                f"| {n} | co-sim, {'recording' if record else 'no MCAP'} | {_fmt(tps)} | {_fmt(None if not tps else 1e3 / tps, '.2f')} | "
                f"{_fmt(r.get('x_floor'), '.2f')} | {_fmt(r.get('period_over_rtt'), '.1f')} | {r['missed_controls']} | "
                f"{_fmt(r['cpu_us_per_agent_tick'])} | {_fmt(r['cpu_us_per_tick_world'])} | {_fmt(r['cpu_us_per_tick_record'])} | "
                f"{cost} | {load} |")
    st = res.get("startup")
    if st:
        s = st["startup"]
        lines += ["", f"Start-up: `chatterfree run {st['scenario']}` ({st['duration_s']:g} s simulated, recording, "
                      f"--no-figures; median of {st['repeats']}), seconds after the command, as seen by a Zenoh client of the bench:", "",
                  "| first process spawned | last spawned | router up | first token | last token | first tick (clock 0) "
                  "| handshake (last token → clock 0) | done → exit | exit | ticks/s |",
                  "|---|---|---|---|---|---|---|---|---|---|",
                  f"| {_fmt(s['spawn_first'], '.2f')} | {_fmt(s['spawn_last'], '.2f')} | {_fmt(s['router_up'], '.2f')} | {_fmt(s['tokens_first'], '.2f')} | {_fmt(s['tokens_last'], '.2f')} | "
                  f"{_fmt(s['first_tick'], '.2f')} | {_fmt(s['handshake'], '.2f')} | {_fmt(s['shutdown'], '.2f')} | "
                  f"{_fmt(s['exit'], '.2f')} | {_fmt(st['ticks_per_s'])} |",
                  "", "One role process, started as `run` starts it but with nobody to connect to "
                      "(interpreter, imports, parsing, one failed connect): CPU s (least of the repeats), modules imported, heaviest top-level imports:", "",
                  "| process | CPU s | modules | heaviest imports (cumulative s) |", "|---|---|---|---|"]
        for role, r in st["roles"].items():
            if role == "python_c_pass":
                lines.append(f"| `python -c pass` | {r['cpu_s']:.3f} | – | |")
            elif role == "bare_import":
                lines.append(f"| `{r['command']}` | {r['cpu_s']:.3f} | – | wall {r['wall_s']:.3f} s |")
            else:
                heavy = ", ".join(f"{name} {t:.3f}" for name, t in r["heaviest"][:3])
                lines.append(f"| {role} | {r['cpu_s']:.3f} | {r['modules']} | {heavy} |")
    if res.get("big"):
        lines += ["", f"Big swarms (ring, {BIG_DURATION:g} s simulated, recording, one run each; memory is the peak sum over "
                      "the orchestrator and all its processes; PSS splits shared pages among their sharers):", "",
                  "| N | launcher | processes | completed | ticks/s | × floor | tick deadline s | missed controls | first tick s | exit s | peak RSS MB | peak PSS MB | load |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in res["big"]:
            s = r["startup"]
            lines.append(f"| {r['n']} | {r.get('launcher') or '–'} | {r['peak_processes']} | {'yes' if r['completed'] else 'no (exit ' + str(r['exit_code']) + ')'} | "
                         f"{_fmt(r['ticks_per_s'])} | {_fmt(r.get('x_floor'), '.2f')} | {_fmt(r.get('deadline_s'), '.2f')} | {r['missed_controls']} | "
                         f"{_fmt(s['first_tick'], '.1f')} | {_fmt(s['exit'], '.1f')} | {_fmt(r['peak_rss_mb'])} | {_fmt(r['peak_pss_mb'])} | "
                         f"{_load(r['loadavg_1min'][0])} |")
    lines += scaling_tables(res)
    lines += ["", "In-process engines (same ring scenarios):", "",
              "| N | engine | ticks | ticks/s (median tick) | ticks/s (mean) | agent-ticks/s |", "|---|---|---|---|---|---|"]
    for r in res["inproc"]:
        lines.append(f"| {r['n']} | {r['engine']} | {r['ticks']} | {r['ticks_per_s']:.0f} | {r['mean_ticks_per_s']:.0f} | {r['agent_ticks_per_s']:.3g} |")
    return "\n".join(lines) + "\n"


def scaling_tables(res: dict) -> list[str]:
    """Start-up against N (fork server and spawned), memory per role process, bytes per tick."""
    st = res.get("startup") or {}
    bare = ((st.get("roles") or {}).get("bare_import") or {}).get("wall_s")
    rows = sorted([r for r in [*res.get("cosim", []), *(res.get("big") or [])] if r.get("record")]
                  + [x for x in (st, st.get("spawned")) if x and x.get("startup")], key=lambda r: (r["n"], r.get("launcher") or ""))
    if not rows:
        return []
    out = ["", "Start-up, memory and traffic against N (recording; seconds after the command; the bare process is "
               f"`{(st.get('roles') or {}).get('bare_import', {}).get('command', 'python -c ...')}`, "
               f"{_fmt(bare, '.2f')} s wall in this run; PSS and USS: the median follower's peak, and the world's; "
               "bytes per tick: what the world, the run's router, received and sent per tick on its TCP connections, from `ss -ti`):", "",
           "| N | launcher | last spawned | router up | last token | clock 0 | clock 0 / bare process | follower PSS MB | "
           "follower USS MB | world PSS MB | router bytes in/tick | router bytes out/tick | load |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["startup"]
        ratio = None if not (bare and s.get("first_tick")) else s["first_tick"] / bare
        loads = r.get("loadavg_1min") or []
        load = _load((min(a for a, _ in loads), max(b for _, b in loads))) if loads else "–"
        out.append(f"| {r['n']} | {r.get('launcher') or '–'} | {_fmt(s.get('spawn_last'), '.1f')} | {_fmt(s.get('router_up'), '.1f')} | "
                   f"{_fmt(s.get('tokens_last'), '.1f')} | {_fmt(s.get('first_tick'), '.1f')} | {_fmt(ratio, '.0f')}× | "
                   f"{_fmt(r.get('pss_mb_follower'), '.1f')} | {_fmt(r.get('uss_mb_follower'), '.1f')} | {_fmt(r.get('pss_mb_world'), '.1f')} | "
                   f"{_fmt(r.get('router_read_bytes_per_tick'))} | {_fmt(r.get('router_written_bytes_per_tick'))} | {load} |")
    return out


def _loadtuple(load) -> str:
    return "–" if not load else "(" + ", ".join(f"{x:.1f}" for x in load) + ")"


def plot(res: dict, path: Path) -> None:
    """Two panels: ticks/s against N (floor, co-sim, in-process), and the co-sim's rate as a
    multiple of the floor together with CPU per agent per tick."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    floor_rows = [r for r in res.get("lockstep_floor", []) if r.get("ticks_per_s")]
    if floor_rows:
        ax.plot([r["n"] for r in floor_rows], [r["ticks_per_s"] for r in floor_rows], "k*-", label="lockstep floor (bare zenoh-python)")
    for record, style in ((False, "o-"), (True, "s--")):
        rows = [r for r in [*res["cosim"], *(res.get("big") or [])] if r["record"] == record and r["ticks_per_s"]]
        if rows:
            ax.plot([r["n"] for r in rows], [r["ticks_per_s"] for r in rows], style,
                    label=f"co-sim {'with' if record else 'without'} recording")
            ax2.plot([r["n"] for r in rows if r.get("x_floor")], [r["x_floor"] for r in rows if r.get("x_floor")], style,
                     label=f"× floor, {'recording' if record else 'no MCAP'}")
    for engine, style in (("reference", "^-"), ("vectorized", "v-")):
        rows = [r for r in res["inproc"] if r["engine"] == engine]
        if rows:
            ax.plot([r["n"] for r in rows], [r["ticks_per_s"] for r in rows], style, label=f"in-process {engine}")
    rtt = res["floor"]["two_process"]["median_us"]
    ax.axhline(1e6 / rtt, color="grey", lw=0.8, ls=":", label=f"1 / RTT ({rtt:.0f} µs)")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("followers N")
    ax.set_ylabel("ticks/s")
    ax.set_title("tick rate")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax2.axhline(1.0, color="k", lw=0.8, ls=":")
    ax2.set_xscale("log", base=2)
    ax2.set_xlabel("followers N")
    ax2.set_ylabel("co-sim ticks/s / floor ticks/s")
    ax2.set_ylim(bottom=0)
    ax2.grid(True, which="both", alpha=0.3)
    cpu = [r for r in res["cosim"] if not r["record"] and r.get("cpu_us_per_agent_tick")]
    if cpu:
        ax3 = ax2.twinx()
        ax3.plot([r["n"] for r in cpu], [r["cpu_us_per_agent_tick"] for r in cpu], "r.-", label="CPU µs per agent per tick")
        rec = [r for r in res["cosim"] if r["record"] and r.get("cpu_us_per_tick_record")]
        ax3.plot([r["n"] for r in rec], [r["cpu_us_per_tick_record"] for r in rec], "m.--", label="recorder CPU µs per tick")
        ax3.set_ylabel("CPU µs")
        ax3.set_ylim(bottom=0)
        ax3.legend(fontsize=7, loc="upper right")
    ax2.legend(fontsize=7, loc="upper left")
    ax2.set_title("cost against N")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
