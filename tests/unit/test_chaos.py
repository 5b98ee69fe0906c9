"""The pure parts of ``chatterfree chaos``: the schedule drawn from a seed, and the invariant
checks on hand-made evidence that holds and that breaks each invariant."""

from __future__ import annotations

import copy

import pytest

from chatterfree.orchestrator.chaos.execute import Executed
from chatterfree.orchestrator.chaos.schedule import (
    ABOVE_MARGIN_S,
    KINDS,
    WINDOW,
    Action,
    expectation,
    make_schedule,
    schedule_from_json,
    schedule_to_json,
)
from chatterfree.orchestrator.chaos.verdict import INVARIANTS, Evidence, check_all
from chatterfree.orchestrator.cli import main

EDGES = [(1, 2), (2, 3), (3, 4), (1, 4)]


def schedule(seed: int, rate: float = 6.0, deadline: float = 2.0, ticks: int = 12000) -> list[Action]:
    return make_schedule(seed, robots=4, edges=EDGES, ticks=ticks, dt=0.01, rate=rate, deadline=deadline)


def test_a_seed_gives_one_schedule_and_another_seed_another():
    assert schedule(7) == schedule(7)
    assert schedule(7) != schedule(8)
    assert schedule_from_json(schedule_to_json(schedule(7))) == schedule(7)


@pytest.mark.parametrize("seed", range(20))
def test_every_schedule_holds_each_kind_and_stops_clear_of_the_deadline(seed):
    deadline = 2.0
    acts = schedule(seed, deadline=deadline)
    assert {a.kind for a in acts} == set(KINDS)
    stops = [a for a in acts if a.kind == "stop"]
    assert {"follower", "leader", "record", "world"} <= {a.role for a in stops}
    follower = [a.seconds for a in stops if a.role == "follower"]
    assert any(s <= deadline / 2 for s in follower) and any(s >= deadline + ABOVE_MARGIN_S for s in follower)
    assert not [s for s in follower if deadline / 2 < s < deadline + ABOVE_MARGIN_S]  # never where load decides
    assert any(a.role == "world" and a.seconds > deadline for a in stops)
    assert all(0.2 <= a.seconds <= 3.0 for a in stops)
    ticks = [a.at_tick for a in acts]
    assert ticks == sorted(ticks) and WINDOW[0] * 12000 <= ticks[0] and ticks[-1] <= WINDOW[1] * 12000
    assert [a.index for a in acts] == list(range(len(acts)))


def test_the_rate_sets_how_many_faults_beyond_the_required_ones():
    assert len(schedule(1, rate=0.0)) == 10
    assert len(schedule(1, rate=30.0)) == 60  # 30 per minute over 120 s


# ---------------------------------------------------------------------- the verdict
KILL = Action(0, 1000, "kill", robot=2, seconds=0.5)
STOP_ABOVE = Action(1, 2000, "stop", robot=3, seconds=2.8)
STOP_WORLD = Action(2, 2500, "stop", role="world", seconds=2.6)
DROP = Action(3, 3000, "drop", edge=(1, 2), seconds=2.0)
DUP = Action(4, 3500, "duplicate", robot=1)
BURST = Action(5, 4000, "malformed", key="clock", count=10)
ACTIONS = [KILL, STOP_ABOVE, STOP_WORLD, DROP, DUP, BURST]
DONE = [Executed(0, "applied", 1000, 1300), Executed(1, "applied", 2000, 2400), Executed(2, "applied", 2500, 2600),
        Executed(3, "applied", 3000, 3200), Executed(4, "applied", 3500, 3700, {"exit_code": 2}),
        Executed(5, "applied", 4000, 4100)]


def good_summary() -> dict:
    s = {"completed": True, "end_reason": "completed", "missing_ticks": [], "stopped_at_tick": 12000, "ticks_planned": 12000,
         "ticks": 12000, "log_matches_world": True, "settle_tol": 0.05, "final_formation_error": 1e-4, "unreachable": [],
         "faults": [{"k": 1010, "type": "fault", "robot": 2, "tick": 1010, "cause": "process_exited"},
                    {"k": 2200, "type": "fault", "robot": 3, "tick": 2200, "cause": "deadline"}],
         "outages": [{"robot": 2, "from_tick": 1010, "to_tick": 1400}, {"robot": 3, "from_tick": 2200, "to_tick": 2300}],
         "intrusions": [{"key": "clock", "source": "abc", "count": 10}],
         "missed_controls": {"count": 490, "runs": [{"robot": 2, "from_tick": 1010, "to_tick": 1400, "count": 390},
                                                    {"robot": 3, "from_tick": 2200, "to_tick": 2300, "count": 100}]},
         "trajectory_sha256": "ab" * 32, "wall_s": 30.0, "processes": [], "run_id": "x"}
    return s


EVENTS = [{"k": 3001, "type": "inject", "op": "drop", "edge": [1, 2], "robot": None, "from_tick": 3001, "to_tick": 3201},
          {"k": 4002, "type": "intrusion", "key": "clock", "source": "abc"}]


def evidence(**changes) -> Evidence:
    s = good_summary()
    log = {k: v for k, v in s.items() if k not in ("wall_s", "processes", "run_id")}
    base = dict(exit_code=3, summary=s, log_summary=log, events=copy.deepcopy(EVENTS), replay_code=0, replay_detail="equal",
                leftovers=[], deadline=2.0)
    base.update(changes)
    return Evidence(**base)


def verdict(ev: Evidence, actions=ACTIONS, done=DONE) -> dict[str, bool]:
    return {v.name: v.held for v in check_all(actions, done, ev)}


def broken(name: str) -> dict[str, bool]:
    want = dict.fromkeys(INVARIANTS, True)
    want[name] = False
    return want


def test_a_run_that_records_every_fault_and_nothing_else_holds_every_invariant():
    assert expectation(KILL, 2.0) == "fault" and expectation(STOP_ABOVE, 2.0) == "fault" and expectation(STOP_WORLD, 2.0) == "nothing"
    assert verdict(evidence()) == dict.fromkeys(INVARIANTS, True)


@pytest.mark.parametrize("change", [{"exit_code": 4}, {"exit_code": 1}, {"leftovers": ["process 1234 follower"]}])
def test_a_run_that_does_not_end_cleanly_breaks_ends(change):
    assert verdict(evidence(**change)) == broken("ends")


@pytest.mark.parametrize("key, value", [("missing_ticks", [{"from_tick": 5, "to_tick": 6, "count": 1}]), ("completed", False),
                                        ("log_matches_world", False), ("stopped_at_tick", 11000)])
def test_a_log_with_a_gap_or_another_hash_breaks_log_whole(key, value):
    ev = evidence()
    ev.summary[key] = value
    ev.log_summary[key] = value
    assert verdict(ev) == broken("log_whole")


def test_summarize_unlike_the_live_summary_breaks_log_whole():
    ev = evidence()
    ev.log_summary["trajectory_sha256"] = "cd" * 32
    assert verdict(ev) == broken("log_whole")


def _edit(ev: Evidence, fn) -> Evidence:
    fn(ev.summary)
    return ev


@pytest.mark.parametrize("edit", [
    lambda s: s["faults"].pop(0),  # a kill not recorded
    lambda s: s["faults"].__setitem__(1, {**s["faults"][1], "tick": 2500}),  # recorded outside its window
    lambda s: s["outages"].pop(1),  # never rejoined
    lambda s: s["faults"].append({"k": 2550, "type": "fault", "robot": 1, "tick": 2550, "cause": "deadline"}),  # a false fault (world away)
    lambda s: s["intrusions"].append({"key": "control/3", "source": "zz", "count": 1}),  # an intrusion nobody made
    lambda s: s["missed_controls"]["runs"].append({"robot": 4, "from_tick": 50, "to_tick": 51, "count": 1}),  # a missed control
])
def test_a_missing_misplaced_or_uncaused_record_breaks_faults_recorded(edit):
    ev = evidence()
    edit(ev.summary)
    ev.log_summary.update({k: ev.summary[k] for k in ("faults", "outages", "intrusions", "missed_controls")})
    assert verdict(ev) == broken("faults_recorded")


@pytest.mark.parametrize("events", [[EVENTS[1]], [EVENTS[0]], [*EVENTS, {"k": 9000, "type": "inject", "op": "isolate", "robot": 4}],
                                    [*EVENTS, {"k": 3600, "type": "duplicate_controller", "robot": 1}]])
def test_missing_or_uncaused_events_break_faults_recorded(events):
    assert verdict(evidence(events=events)) == broken("faults_recorded")


def test_a_second_burst_on_a_key_is_recorded_in_its_count():
    """The world announces the first intrusion of a (key, source) only: a later burst shows in the count."""
    again = Action(6, 5000, "malformed", key="clock", count=10)
    done = [*DONE, Executed(6, "applied", 5000, 5100)]
    assert verdict(evidence(), actions=[*ACTIONS, again], done=done) == dict.fromkeys(INVARIANTS, True)
    ev = evidence()
    ev.summary["intrusions"][0]["count"] = 1  # one sample counted for two bursts
    assert verdict(ev, actions=[*ACTIONS, again], done=done) == broken("faults_recorded")


def test_a_fault_skipped_or_never_reached_breaks_faults_recorded():
    skipped = [*DONE[:5], Executed(5, "skipped", 9000, detail={"why": "not begun by tick 7200"})]
    assert verdict(evidence(), done=skipped) == broken("faults_recorded")
    assert verdict(evidence(), done=DONE[:5]) == broken("faults_recorded")


def test_a_duplicate_that_was_not_refused_breaks_faults_recorded():
    done = [*DONE[:4], Executed(4, "applied", 3500, 3700, {"exit_code": 3}), DONE[5]]
    assert verdict(evidence(), done=done) == broken("faults_recorded")


def test_a_replay_off_the_runs_hash_breaks_exact_replay():
    assert verdict(evidence(replay_code=3)) == broken("exact_replay")
    assert verdict(evidence(replay_code=None)) == broken("exact_replay")


def test_a_formation_that_does_not_settle_breaks_converges_unless_the_graph_forbids():
    ev = evidence()
    ev.summary["final_formation_error"] = ev.log_summary["final_formation_error"] = 0.2
    assert verdict(ev) == broken("converges")
    ev.summary["unreachable"] = ev.log_summary["unreachable"] = [{"robot": 4, "from_tick": 100, "to_tick": 12000}]
    assert verdict(ev) == dict.fromkeys(INVARIANTS, True)


@pytest.mark.parametrize("argv, what", [
    (["chaos", "nosuch"], "nosuch"), (["chaos", "paper", "--duration", "0"], "--duration"),
    (["chaos", "paper", "--duration", "1e9"], "--duration"), (["chaos", "paper", "--rate", "-1"], "--rate"),
    (["chaos", "paper", "--rate", "nan"], "--rate"), (["chaos", "paper", "--seed", "x"], "--seed"),
    (["chaos", "paper", "--speed", "0"], "--speed"), (["chaos", "paper", "--speed", "1e3"], "--speed"),
    (["reproduce", "/nonexistent/run"], "no such directory")])
def test_bad_input_is_one_line_and_exit_2(argv, what, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's refusal of a flag
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and what in err[0]


def test_reproduce_of_a_directory_without_a_log_is_exit_2(tmp_path, capsys):
    assert main(["reproduce", str(tmp_path)]) == 2
    assert "no run.mcap" in capsys.readouterr().err
