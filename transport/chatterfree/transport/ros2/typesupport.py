"""Type names and RIHS01 type hashes (REP-2016) per ROS 2 distro, from rosbags' typestores.

rosbags ships the message definitions of every distro and computes RIHS01 hashes from them;
Humble's rosidl had no type hashes, so its keys carry ``TypeHashNotSupported``. Rolling has no
typestore of its own: it takes rosbags' newest (Lyrical), whose hashes of the messages we
speak equal Jazzy's and Kilted's.
"""

from __future__ import annotations

from functools import cache
from typing import Any

from .rmw import TYPE_HASH_NOT_SUPPORTED, dds_type_name

__all__ = ["DISTROS", "INSTALL_HINT", "Ros2Unavailable", "require", "check_distro", "typestore", "type_hash", "type_name"]

#: distro -> the rosbags typestore holding its message definitions
DISTROS = {"jazzy": "ros2_jazzy", "kilted": "ros2_kilted", "rolling": "ros2_lyrical", "humble": "ros2_humble"}
INSTALL_HINT = "pip install 'chatterfree[ros2]'"


class Ros2Unavailable(RuntimeError):
    """The ``[ros2]`` extra (rosbags, xxhash) is not installed."""


def require() -> None:
    """Raise :class:`Ros2Unavailable` (one line, with the fix) unless rosbags and xxhash import."""
    try:
        import rosbags.typesys  # noqa: F401
        import xxhash  # noqa: F401
    except ImportError as exc:
        raise Ros2Unavailable(f"ROS 2 support needs the ros2 extra ({exc.name} is missing): {INSTALL_HINT}") from None


def check_distro(distro: str) -> str:
    if distro not in DISTROS:
        raise ValueError(f"unknown ROS 2 distro {distro!r}: choose one of {', '.join(DISTROS)}")
    return distro


@cache
def typestore(distro: str) -> Any:
    """rosbags' typestore of ``distro``."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores(DISTROS[check_distro(distro)]))


def type_hash(msgtype: str, distro: str) -> str:
    """The hash field of ``msgtype``'s keys and tokens in ``distro`` (``RIHS01_<64 hex>``)."""
    if check_distro(distro) == "humble":
        return TYPE_HASH_NOT_SUPPORTED
    return str(typestore(distro).hash_rihs01(msgtype))


def type_name(msgtype: str) -> str:
    """The DDS name of ``msgtype`` as keys and tokens carry it."""
    return dds_type_name(msgtype)
