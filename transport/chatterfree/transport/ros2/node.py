"""A ROS 2 node on a Zenoh session: what ``ros2 topic list`` sees, and samples it can take.

In the ``rmw_zenoh`` format the node declares its ``NN`` token, every publisher its ``MP``
token and every subscriber its ``MS`` token (:mod:`.rmw`), and each put carries the 33-byte
attachment with the publisher's own sequence number (1, 2, ...), the wall-clock time and the
publisher's GID. As rmw_zenoh does for keep-last publishers, puts use DROP congestion control
unless asked to BLOCK: a ROS 2 subscriber that does not keep up then loses samples and never
blocks this process. In the
``ros2dds`` format (zenoh-plugin-ros2dds) keys are the topic names alone, there are no tokens
and no attachment.

Subscribers read on a ring channel (the newest ``capacity`` samples; the rest are counted as
dropped by the caller from the sequence numbers) drained by the caller's thread, with no
Python callback per sample. A sample that is not what the topic promises (no or a malformed
attachment, undecodable CDR) is counted by its reason in ``rejected`` and never raises.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import zenoh
import zenoh.handlers

from .cdr import CdrError, Odometry, Twist, decode_odometry, decode_twist
from .messages import ODOMETRY, TWIST, Topic
from .rmw import FORMATS, Attachment, AttachmentError, EntityInfo, NodeInfo, Qos, bridge_key, pack_attachment, parse_attachment
from .typesupport import type_hash, type_name

__all__ = ["RosNode", "RosPublisher", "RosSubscriber", "RosSample", "Taken", "OdometryReader", "TwistReader"]

T = TypeVar("T")


def _undeclare(*entities: Any) -> None:
    """Undeclare Zenoh entities (None: nothing), ignoring the ones the session already dropped."""
    for entity in entities:
        if entity is not None:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass


class RosPublisher:
    """One topic's publisher: :meth:`put` a CDR payload."""

    def __init__(self, session: zenoh.Session, key: str, entity: EntityInfo | None, reliable: bool, block: bool = False) -> None:
        self.key = key
        self.session = session
        self.entity = entity
        self.gid = entity.gid() if entity is not None else b""
        self.sequence = 0
        self.pub = session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT)
        self.token = session.liveliness().declare_token(entity.token()) if entity is not None else None

    def put(self, payload: bytes, source_ns: int | None = None, *, last: bool = False) -> None:
        """Publish one message (``source_ns``: its source timestamp, default now, ns since the epoch).
        ``last``: a message that must not be dropped (a stop command as the process leaves): sent
        at once (express) with BLOCK congestion control, whatever this publisher's own."""
        att = None
        if self.entity is not None:
            self.sequence += 1
            att = pack_attachment(self.sequence, time.time_ns() if source_ns is None else source_ns, self.gid)
        if last:
            self.session.put(self.key, payload, congestion_control=zenoh.CongestionControl.BLOCK, express=True, attachment=att)
        else:
            self.pub.put(payload, attachment=att)

    def close(self) -> None:
        _undeclare(self.token, self.pub)


@dataclass(frozen=True)
class RosSample:
    """One accepted sample: its payload, its attachment (None in the ros2dds format), when it was taken."""

    payload: bytes
    attachment: Attachment | None
    taken_ns: int  # time.time_ns() when the caller took it

    def age_ns(self, now_ns: int | None = None) -> int:
        """How old the sample is: now minus its source timestamp (the time it was taken without one)."""
        now = time.time_ns() if now_ns is None else now_ns
        return now - (self.attachment.source_ns if self.attachment is not None else self.taken_ns)


class RosSubscriber:
    """One topic's subscriber on a ring channel of ``capacity`` samples; :meth:`take` drains it."""

    def __init__(self, session: zenoh.Session, key: str, entity: EntityInfo | None, capacity: int) -> None:
        self.key = key
        self.entity = entity
        self.attached = entity is not None
        self.rejected: Counter[str] = Counter()
        self.taken = 0
        self.sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self.token = session.liveliness().declare_token(entity.token()) if entity is not None else None

    def take(self) -> list[RosSample]:
        """Every sample queued now, oldest first, without waiting; rejected ones counted by reason."""
        out: list[RosSample] = []
        while True:
            sample = self.sub.try_recv()
            if sample is None:
                return out
            att = None
            if self.attached:
                raw = sample.attachment
                try:
                    att = parse_attachment(None if raw is None else raw.to_bytes())
                except AttachmentError as exc:
                    self.rejected[exc.reason] += 1
                    continue
            self.taken += 1
            out.append(RosSample(sample.payload.to_bytes(), att, time.time_ns()))

    def close(self) -> None:
        _undeclare(self.token, self.sub)


@dataclass(frozen=True)
class Taken(Generic[T]):
    """The newest decoded message of a topic, with the sample it came in."""

    msg: T
    sample: RosSample

    def age_ns(self, now_ns: int | None = None) -> int:
        return self.sample.age_ns(now_ns)


class _Reader(Generic[T]):
    """A subscriber whose samples are decoded; :meth:`newest` is the latest valid one."""

    def __init__(self, sub: RosSubscriber, decode: Callable[[bytes], T]) -> None:
        self.sub = sub
        self._decode = decode
        self.last: Taken[T] | None = None

    @property
    def rejected(self) -> Counter[str]:
        return self.sub.rejected

    def take(self) -> list[Taken[T]]:
        """Every valid message queued now, oldest first."""
        out: list[Taken[T]] = []
        for s in self.sub.take():
            try:
                out.append(Taken(self._decode(s.payload), s))
            except CdrError as exc:
                self.sub.rejected[exc.reason] += 1
        if out:
            self.last = out[-1]
        return out

    def newest(self) -> Taken[T] | None:
        """The newest valid message so far (this call's or an earlier one's), or None."""
        self.take()
        return self.last

    def close(self) -> None:
        self.sub.close()


class OdometryReader(_Reader[Odometry]):
    def __init__(self, sub: RosSubscriber) -> None:
        super().__init__(sub, decode_odometry)


class TwistReader(_Reader[Twist]):
    def __init__(self, sub: RosSubscriber) -> None:
        super().__init__(sub, decode_twist)


class RosNode:
    """A ROS 2 node named ``namespace/name`` in ``domain`` on an open Zenoh session."""

    def __init__(self, session: zenoh.Session, *, name: str, namespace: str = "/", domain: int = 0, distro: str = "jazzy",
                 format: str = "rmw_zenoh", enclave: str = "/") -> None:
        if format not in FORMATS:
            raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
        self.session = session
        self.format = format
        self.distro = distro
        self.info = NodeInfo(domain, str(session.info.zid()), 0, name, namespace, enclave)
        self._next_id = 1
        self._entities: list[Any] = []
        self._watches: list[Any] = []
        self.foreign: Counter[str] = Counter()  # samples other sessions put on our publishers' topics
        self.token = session.liveliness().declare_token(self.info.token()) if format == "rmw_zenoh" else None

    def _entity(self, kind: str, topic: str, msgtype: str, qos: Qos) -> EntityInfo | None:
        if self.format != "rmw_zenoh":
            return None
        entity = EntityInfo(self.info, self._next_id, kind, topic, type_name(msgtype), type_hash(msgtype, self.distro), qos)
        self._next_id += 1
        return entity

    def key(self, topic: str, msgtype: str) -> str:
        """The Zenoh key of ``topic`` in this node's format."""
        if self.format != "rmw_zenoh":
            return bridge_key(topic)
        return EntityInfo(self.info, 0, "MP", topic, type_name(msgtype), type_hash(msgtype, self.distro)).key()

    def publisher(self, topic: Topic, *, block: bool = False) -> RosPublisher:
        """``block``: BLOCK congestion control, so that a subscriber that keeps up gets every sample
        and one that does not slows this publisher down (default DROP, as rmw_zenoh's keep-last)."""
        entity = self._entity("MP", topic.name, topic.msgtype, topic.qos)
        pub = RosPublisher(self.session, self.key(topic.name, topic.msgtype), entity, reliable=topic.qos.reliability != 2, block=block)
        self._entities.append(pub)
        return pub

    def watch_foreign(self, topic: Topic) -> None:
        """Count, in :attr:`foreign`, the samples another session puts on ``topic`` (a second
        publisher of a topic this node publishes: a robot, another mirror). The callback only counts."""
        name = topic.name
        counts = self.foreign

        def on_sample(_sample: zenoh.Sample) -> None:
            counts[name] += 1

        self._watches.append(self.session.declare_subscriber(self.key(topic.name, topic.msgtype), on_sample,
                                                             allowed_origin=zenoh.Locality.REMOTE))

    def announce_subscription(self, topic: Topic) -> str:
        """Declare this node's subscription of ``topic`` on the ROS 2 graph (its ``MS`` token in the
        rmw_zenoh format) for samples the caller takes itself; returns the topic's data key."""
        entity = self._entity("MS", topic.name, topic.msgtype, topic.qos)
        if entity is not None:
            self._watches.append(self.session.liveliness().declare_token(entity.token()))
        return self.key(topic.name, topic.msgtype)

    def subscriber(self, topic: Topic, capacity: int = 64) -> RosSubscriber:
        entity = self._entity("MS", topic.name, topic.msgtype, topic.qos)
        sub = RosSubscriber(self.session, self.key(topic.name, topic.msgtype), entity, capacity)
        self._entities.append(sub)
        return sub

    def odometry(self, name: str, qos: Qos = Qos(depth=10), capacity: int = 64) -> OdometryReader:
        """A reader of nav_msgs/msg/Odometry on ``name`` (fully qualified)."""
        return OdometryReader(self.subscriber(Topic(name, ODOMETRY, qos), capacity))

    def twists(self, name: str, qos: Qos = Qos(depth=10), capacity: int = 64) -> TwistReader:
        """A reader of geometry_msgs/msg/Twist on ``name`` (fully qualified)."""
        return TwistReader(self.subscriber(Topic(name, TWIST, qos), capacity))

    def close(self) -> None:
        """Undeclare every publisher, subscriber and token of this node (the session stays open)."""
        _undeclare(*self._watches)
        self._watches.clear()
        for entity in reversed(self._entities):
            entity.close()
        self._entities.clear()
        _undeclare(self.token)
        self.token = None
