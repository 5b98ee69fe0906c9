"""CDR (XCDR1, little endian) of the four messages chatterfree speaks, precompiled (pure: no rosbags).

rosbags' ``serialize_cdr`` is generic Python: about 170 us to build and serialise one Odometry
here, which a bridge of 64 robots would pay 64 times a tick. These encoders lay out each
message once (the frame names of a robot never change) into one :class:`struct.Struct`, so a
message is one ``pack`` call. ``tests/unit/test_ros2_contract.py`` checks every encoder byte for
byte against rosbags' serialiser and every decoder against its deserialiser.

Layout rules: a 4-byte encapsulation header ``00 01 00 00`` (CDR, little endian), then the
fields in order, each primitive aligned to its size counted from the end of the header; a
string is a uint32 length that includes the terminating NUL, the bytes, the NUL; a sequence a
uint32 count, then its elements; a fixed array its elements alone.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import NamedTuple

__all__ = ["ENCAPSULATION", "CdrError", "TwistEncoder", "ClockEncoder", "OdometryEncoder", "TFEncoder", "Odometry", "Twist",
           "decode_odometry", "decode_twist", "MAX_FRAME_ID"]

ENCAPSULATION = b"\x00\x01\x00\x00"
MAX_FRAME_ID = 256  # bytes of a frame id we accept from a foreign publisher
_COVARIANCE = 36 * 8


class CdrError(ValueError):
    """A payload that is not the message it claims to be; ``reason`` names why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class _Layout:
    """Builds one struct format for a message whose strings are known in advance."""

    def __init__(self) -> None:
        self.parts = ["<4s"]
        self.off = 0  # from the end of the encapsulation header
        self.consts: list[object] = []

    def align(self, n: int) -> None:
        pad = -self.off % n
        if pad:
            self.parts.append(f"{pad}x")
            self.off += pad

    def prim(self, code: str, count: int = 1) -> None:
        size = struct.calcsize("<" + code)
        self.align(size)
        self.parts.append(f"{count}{code}")
        self.off += size * count

    def string(self, text: str) -> tuple[int, bytes]:
        data = text.encode() + b"\0"
        self.align(4)
        self.parts.append(f"I{len(data)}s")
        self.off += 4 + len(data)
        return len(data), data

    def zeros(self, alignment: int, nbytes: int) -> None:
        self.align(alignment)
        self.parts.append(f"{nbytes}x")
        self.off += nbytes

    def compile(self) -> struct.Struct:
        return struct.Struct("".join(self.parts))


class TwistEncoder:
    """geometry_msgs/msg/Twist: linear and angular Vector3 (52 bytes)."""

    def __init__(self) -> None:
        lay = _Layout()
        lay.prim("d", 6)
        self._s = lay.compile()

    def pack(self, linear: Sequence[float], angular: Sequence[float]) -> bytes:
        return self._s.pack(ENCAPSULATION, *linear, *angular)

    def planar(self, v: float, omega: float) -> bytes:
        """A unicycle's command: linear.x = v (m/s), angular.z = omega (rad/s)."""
        return self._s.pack(ENCAPSULATION, v, 0.0, 0.0, 0.0, 0.0, omega)


class ClockEncoder:
    """rosgraph_msgs/msg/Clock: builtin_interfaces/Time (int32 sec, uint32 nanosec)."""

    def __init__(self) -> None:
        lay = _Layout()
        lay.prim("i")
        lay.prim("I")
        self._s = lay.compile()

    def pack(self, sec: int, nanosec: int) -> bytes:
        return self._s.pack(ENCAPSULATION, sec, nanosec)


class OdometryEncoder:
    """nav_msgs/msg/Odometry of one robot: header (stamp, frame_id), child_frame_id, pose and
    twist with zero covariances."""

    def __init__(self, frame_id: str, child_frame_id: str) -> None:
        lay = _Layout()
        lay.prim("i")
        lay.prim("I")
        frame = lay.string(frame_id)
        child = lay.string(child_frame_id)
        lay.prim("d", 7)  # pose: position xyz, orientation xyzw
        lay.zeros(8, _COVARIANCE)
        lay.prim("d", 6)  # twist: linear xyz, angular xyz
        lay.zeros(8, _COVARIANCE)
        self._s = lay.compile()
        self._strings = (*frame, *child)

    def pack(self, sec: int, nanosec: int, position: Sequence[float], orientation: Sequence[float], linear: Sequence[float],
             angular: Sequence[float]) -> bytes:
        return self._s.pack(ENCAPSULATION, sec, nanosec, *self._strings, *position, *orientation, *linear, *angular)

    def planar(self, sec: int, nanosec: int, x: float, y: float, qz: float, qw: float, v: float, omega: float) -> bytes:
        """A body in the plane: position (x, y, 0), the yaw quaternion (0, 0, qz, qw), the twist
        linear.x = v, angular.z = omega (the same bytes as :meth:`pack`, without its tuples)."""
        f, fb, c, cb = self._strings
        return self._s.pack(ENCAPSULATION, sec, nanosec, f, fb, c, cb, x, y, 0.0, 0.0, 0.0, qz, qw, v, 0.0, 0.0, 0.0, 0.0, omega)


class TFEncoder:
    """tf2_msgs/msg/TFMessage of a fixed list of (parent, child) frames, all stamped alike."""

    def __init__(self, frames: Sequence[tuple[str, str]]) -> None:
        lay = _Layout()
        lay.prim("I")  # sequence length
        self._strings: list[tuple[object, ...]] = []
        for parent, child in frames:
            lay.prim("i")
            lay.prim("I")
            p = lay.string(parent)
            c = lay.string(child)
            lay.prim("d", 7)  # translation xyz, rotation xyzw
            self._strings.append((*p, *c))
        self._s = lay.compile()
        self.count = len(frames)

    def pack(self, sec: int, nanosec: int, transforms: Sequence[Sequence[float]]) -> bytes:
        if len(transforms) != self.count:
            raise ValueError(f"{self.count} transforms expected, got {len(transforms)}")
        args: list[object] = [ENCAPSULATION, self.count]
        for strings, tr in zip(self._strings, transforms):
            args += (sec, nanosec, *strings, *tr)
        return self._s.pack(*args)

    def planar(self, sec: int, nanosec: int, bodies: Sequence[tuple[float, float, float, float]]) -> bytes:
        """The frames taken in pairs, (world, odom) then (odom, base_link) of one body each: the
        first of a pair is the identity, the second the body at (x, y, 0) turned by the yaw
        quaternion (0, 0, qz, qw), from ``bodies`` = (x, y, qz, qw) each (the bytes of :meth:`pack`)."""
        if 2 * len(bodies) != self.count:
            raise ValueError(f"{self.count // 2} bodies expected, got {len(bodies)}")
        args: list[object] = [ENCAPSULATION, self.count]
        strings = self._strings
        for i, (x, y, qz, qw) in enumerate(bodies):
            args += (sec, nanosec, *strings[2 * i], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
                     sec, nanosec, *strings[2 * i + 1], x, y, 0.0, 0.0, 0.0, qz, qw)
        return self._s.pack(*args)


class _Reader:
    __slots__ = ("buf", "off")

    def __init__(self, buf: bytes) -> None:
        if len(buf) < 4:
            raise CdrError("cdr_short")
        if buf[:2] != ENCAPSULATION[:2]:
            raise CdrError("cdr_encapsulation")
        self.buf = buf
        self.off = 4

    def take(self, fmt: str, size: int, alignment: int) -> tuple[object, ...]:
        self.off += -(self.off - 4) % alignment
        end = self.off + size
        if end > len(self.buf):
            raise CdrError("cdr_short")
        out = struct.unpack_from(fmt, self.buf, self.off)
        self.off = end
        return out

    def string(self) -> str:
        (n,) = self.take("<I", 4, 4)
        assert isinstance(n, int)
        if n < 1 or n > MAX_FRAME_ID:
            raise CdrError("cdr_string")
        if self.off + n > len(self.buf):
            raise CdrError("cdr_short")
        if self.buf[self.off + n - 1] != 0:
            raise CdrError("cdr_string")
        raw = self.buf[self.off:self.off + n - 1]
        self.off += n
        try:
            return raw.decode()
        except UnicodeDecodeError:
            raise CdrError("cdr_string") from None

    def doubles(self, n: int) -> tuple[float, ...]:
        vals = self.take(f"<{n}d", 8 * n, 8)
        if not all(math.isfinite(v) for v in vals):  # type: ignore[arg-type]
            raise CdrError("not_finite")
        return vals  # type: ignore[return-value]


class Twist(NamedTuple):
    linear: tuple[float, float, float]
    angular: tuple[float, float, float]


class Odometry(NamedTuple):
    sec: int
    nanosec: int
    frame_id: str
    child_frame_id: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # x, y, z, w
    linear: tuple[float, float, float]
    angular: tuple[float, float, float]

    @property
    def stamp_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec

    @property
    def yaw(self) -> float:
        """Heading about z (REP-103: counter-clockwise from x) of the orientation quaternion."""
        x, y, z, w = self.orientation
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def decode_twist(payload: bytes) -> Twist:
    """A geometry_msgs/msg/Twist; CdrError with the reason for anything else."""
    r = _Reader(payload)
    v = r.doubles(6)
    return Twist((v[0], v[1], v[2]), (v[3], v[4], v[5]))


def decode_odometry(payload: bytes) -> Odometry:
    """A nav_msgs/msg/Odometry (covariances skipped); CdrError with the reason for anything else."""
    r = _Reader(payload)
    sec, nanosec = r.take("<iI", 8, 4)
    frame = r.string()
    child = r.string()
    pose = r.doubles(7)
    r.take(f"<{_COVARIANCE}x", _COVARIANCE, 8)
    twist = r.doubles(6)
    r.take(f"<{_COVARIANCE}x", _COVARIANCE, 8)
    assert isinstance(sec, int) and isinstance(nanosec, int)
    return Odometry(sec, nanosec, frame, child, (pose[0], pose[1], pose[2]), (pose[3], pose[4], pose[5], pose[6]),
                    (twist[0], twist[1], twist[2]), (twist[3], twist[4], twist[5]))
