"""``chatterfree rosbag RUN.mcap --out DIR``: a run log as a rosbag2 bag.

The log is read through the one log reader (:func:`chatterfree.recorder.runlog.load_run`), and
every tick k = 0..K of its trace becomes the messages a live mirror publishes
(:class:`chatterfree.transport.ros2.messages.RunTopics`), plus ``/<ns>/cmd_vel`` (a bag drives
nothing until someone plays it), stamped with the sim time ``k dt``. rosbags writes the bag:
``metadata.yaml`` (rosbag2 version 9) and one MCAP file with the ``ros2`` profile, ``cdr``
messages, ``ros2msg`` schemas of the distro's message definitions, the type hashes and each
topic's ``offered_qos_profiles``, zstd-compressed chunks. ``ros2 bag info``, ``ros2 bag play``,
Foxglove and rosbags' ``AnyReader`` open it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from chatterfree.runtime.exits import UsageError

__all__ = ["BagReport", "export", "bag_qos"]


@dataclass(frozen=True)
class BagReport:
    out: Path
    ticks: int  # ticks 0..ticks - 1 with their twist, and the final tick
    messages: int
    topics: int

    def line(self) -> str:
        return f"wrote {self.out} (rosbag2, MCAP storage): {self.messages} messages on {self.topics} topics, ticks 0..{self.ticks}"


def bag_qos(qos: Any) -> Any:
    """rosbags' QoS profile of one of our :class:`~chatterfree.transport.ros2.rmw.Qos`."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    return Qos(QosHistory(qos.history), qos.depth, QosReliability(qos.reliability), QosDurability(qos.durability),
               QosTime(*qos.deadline), QosTime(*qos.lifespan), QosLiveliness(qos.liveliness), QosTime(*qos.lease), False)


def export(log: str | Path, out: str | Path, *, namespace: str = "robot{i}", distro: str = "jazzy") -> BagReport:
    """Write the bag of run log ``log`` to the new directory ``out``."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer, WriterError

    from chatterfree.recorder.runlog import load_run
    from chatterfree.transport.ros2.messages import RunTopics
    from chatterfree.transport.ros2.typesupport import typestore

    dest = Path(out)
    if dest.exists():
        raise UsageError(f"--out {dest}: exists already (a bag is written into a new directory)")
    run = load_run(log)
    sc, trace = run.scenario, run.trace
    topics = RunTopics(sc.n, namespace, cmd_vel=True)
    store = typestore(distro)
    messages = 0
    writer = Writer(dest, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    try:
        writer.open()
    except (WriterError, OSError) as exc:
        raise UsageError(f"--out {dest}: {exc}") from None
    try:
        conns = {t.name: writer.add_connection(t.name, t.msgtype, typestore=store, offered_qos_profiles=[bag_qos(t.qos)])
                 for t in topics.topics()}
        K = trace.ticks
        for k in range(K + 1):
            t_ns = round(k * sc.dt * 1e9)
            applied = trace.applied[k].tolist() if k < K else None
            for topic, payload in topics.tick(t_ns, trace.poses[k].tolist(), trace.leader[k].tolist(), applied):
                writer.write(conns[topic.name], t_ns, payload)
                messages += 1
    except BaseException:
        writer.abort()
        raise
    writer.close()
    return BagReport(dest, K, messages, len(conns))
