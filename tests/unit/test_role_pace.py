"""A paced role (``Role.PACE_S``) takes its inputs in batches: the loop's recv drains what has
queued at most once per pace and sleeps in between, woken by no sample; on a fake clock."""

from __future__ import annotations

from chatterfree.agents.follower import Follower
from chatterfree.agents.leader import Leader
from chatterfree.orchestrator.launch.watch import RunWatch, WatchConfig
from chatterfree.recorder.recorder import Recorder
from chatterfree.ros2.bridge import Bridge
from chatterfree.runtime.role import NAP_S, Role, paced
from chatterfree.transport.link import Item
from chatterfree.world.lockstep import World


class Source:
    """A Link as the paced recv sees it: items queued at given times, on a clock that sleeping moves."""

    def __init__(self, arrivals: list[tuple[float, str]]) -> None:
        self.t = 0.0
        self.arrivals = sorted(arrivals)
        self.slept: list[float] = []
        self.waits: list[tuple[str | None, float | None]] = []  # blocking recv calls
        self.stopped = False
        self.stop_after_naps: int | None = None

    def now(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        assert 0 < s <= NAP_S
        self.slept.append(s)
        self.t += s
        if self.stop_after_naps is not None and len(self.slept) >= self.stop_after_naps:
            self.stopped = True

    def _queued(self) -> list[Item]:
        out = [Item(tag, "k", b"x", None, 0) for at, tag in self.arrivals if at <= self.t]
        self.arrivals = [(at, tag) for at, tag in self.arrivals if at > self.t]
        return out

    def drain(self) -> list[Item]:
        return self._queued()

    def recv(self, wait_on: str | None, deadline: float | None) -> Item | None:
        """Blocks until the next arrival or the deadline."""
        self.waits.append((wait_on, deadline))
        if not self.arrivals or (deadline is not None and self.arrivals[0][0] > deadline):
            self.t = max(self.t, deadline if deadline is not None else self.t)
            return None
        self.t = max(self.t, self.arrivals[0][0])
        return self._queued()[0]  # one at a time, as a channel gives them


def take(src: Source, pace: float = 0.02):
    return paced(src.recv, src.drain, pace, lambda: src.stopped, now=src.now, sleep=src.sleep)


def test_what_queued_comes_in_one_batch_per_pace_without_a_wake_per_sample():
    src = Source([(0.0, "a"), (0.0, "b"), (0.004, "c"), (0.008, "d"), (0.012, "e")])
    recv = take(src)
    got = [recv("a", 10.0), recv("a", 10.0)]
    assert [i.tag for i in got] == ["a", "b"] and src.t == 0.0 and not src.waits  # the first batch at once
    got = [recv("a", 10.0), recv("a", 10.0), recv("a", 10.0)]
    assert [i.tag for i in got] == ["c", "d", "e"], "the second batch holds all three"
    assert abs(src.t - 0.02) < 1e-12 and not src.waits, "it slept until the pace was over, not woken by c, d, e"


def test_nothing_queued_when_the_batch_is_due_waits_for_the_next_item_as_recv_does():
    src = Source([(0.05, "a"), (0.051, "b")])
    recv = take(src)
    assert recv("a", 1.0).tag == "a" and src.waits == [("a", 1.0)] and src.t == 0.05
    assert recv("a", 1.0).tag == "b" and abs(src.t - 0.07) < 1e-12, "the next batch comes a pace after the wake"


def test_a_deadline_before_the_next_batch_ends_the_rest_and_returns_none():
    src = Source([(0.0, "a"), (0.001, "b")])
    recv = take(src, pace=0.5)
    assert recv(None, None).tag == "a"
    assert recv(None, 0.1) is None and abs(src.t - 0.1) < 1e-12, "the deadline, not the pace"
    assert src.arrivals == [(0.001, "b")], "b is left queued, for the loop's drain at its deadline"
    assert all(s <= NAP_S for s in src.slept)


def test_a_stop_ends_the_rest_within_a_nap():
    src = Source([(0.0, "a")])
    recv = take(src, pace=5.0)
    assert recv(None, None).tag == "a"
    src.stop_after_naps = 1  # a signal comes during the first nap
    assert recv(None, 100.0) is None  # nothing queued: then recv's own wait, which returns at the deadline
    assert len(src.slept) == 1, "one nap, then the stop is seen, long before the pace of 5 s"


def test_only_the_observers_are_paced():
    """The ROS 2 mirror and the orchestrator's watch take their ticks in batches; no role of the
    lockstep itself does (each of their ticks holds up the world)."""
    assert Role.PACE_S is None
    assert Bridge.PACE_S is not None and 0 < Bridge.PACE_S <= 0.05
    assert RunWatch.PACE_S is not None and 0 < RunWatch.PACE_S <= WatchConfig.every_s
    assert World.PACE_S is Follower.PACE_S is Leader.PACE_S is Recorder.PACE_S is None
