"""The rmw_zenoh wire contract, as a ROS 2 graph on Zenoh sees it (pure: no Zenoh, no rosbags).

Sources (ros2/rmw_zenoh): ``docs/design.md`` (key expressions, liveliness tokens, the
attachment), ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`` (token parts, name mangling,
``qos_to_keyexpr``, the GID as XXH3-128 of the token), ``qos.cpp`` (the defaults the QoS field
leaves out), ``attachment_helpers.cpp`` and ``rmw_publisher_data.cpp`` (what every put carries).

* data key: ``<domain>/<fully qualified name without its leading and trailing '/'>/<type>/<hash>``;
* node token: ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>``;
* entity token: ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<MP|MS>/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>``,
  names with each ``/`` replaced by ``%`` (the root namespace and enclave ``/`` become ``%``);
* attachment (33 bytes): int64 LE sequence number (1, 2, ... per publisher), int64 LE source
  timestamp (ns since the Unix epoch), ``0x10`` (the GID's length, as zenoh-cpp's serializer
  writes it), the 16-byte GID.

The DDS bridge (zenoh-plugin-ros2dds) keys a topic by its name alone and carries the same CDR,
with no attachment and no rmw_zenoh token.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from typing import NamedTuple

__all__ = [
    "ADMIN_SPACE", "TYPE_HASH_NOT_SUPPORTED", "DOMAIN_MAX", "FORMATS", "ATTACHMENT_BYTES", "GID_BYTES",
    "Qos", "RELIABLE", "BEST_EFFORT", "VOLATILE", "TRANSIENT_LOCAL", "KEEP_LAST", "KEEP_ALL", "DURATION_INFINITE",
    "NodeInfo", "EntityInfo", "Attachment", "AttachmentError", "mangle", "strip_slashes", "dds_type_name", "data_key",
    "bridge_key", "gid_of", "pack_attachment", "parse_attachment", "validate_domain", "namespace_of", "check_namespace_template",
    "fully_qualified", "liveliness_prefix",
]

ADMIN_SPACE = "@ros2_lv"
#: the type hash field of distros without type hashes (Humble)
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"
#: ROS_DOMAIN_ID range (rmw_zenoh takes any number; DDS ports limit the rest of ROS 2 to 0..232)
DOMAIN_MAX = 232
FORMATS = ("rmw_zenoh", "ros2dds")
GID_BYTES = 16
ENTITY_KINDS = ("MP", "MS", "SS", "SC")
ATTACHMENT_BYTES = 8 + 8 + 1 + GID_BYTES
_ATTACHMENT = struct.Struct(f"<qqB{GID_BYTES}s")

# rmw/types.h enum values
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
AUTOMATIC = 1
DURATION_INFINITE = (9223372036, 854775807)  # RMW_DURATION_INFINITE as (sec, nsec)


@dataclass(frozen=True)
class Qos:
    """A publisher's or subscription's QoS; the defaults are rmw_zenoh's (``qos.cpp``)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = DURATION_INFINITE
    lifespan: tuple[int, int] = DURATION_INFINITE
    liveliness: int = AUTOMATIC
    lease: tuple[int, int] = DURATION_INFINITE

    def token(self) -> str:
        """The token's QoS field: ``rel:dur:hist,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns``
        with every value equal to the default left empty (keep-last 10 is ``::,10:,:,:,,``)."""
        d = Qos()

        def part(value: object, default: object) -> str:
            return "" if value == default else str(value)

        return ":".join((
            part(self.reliability, d.reliability), part(self.durability, d.durability),
            f"{part(self.history, d.history)},{part(self.depth, d.depth)}",
            f"{part(self.deadline[0], d.deadline[0])},{part(self.deadline[1], d.deadline[1])}",
            f"{part(self.lifespan[0], d.lifespan[0])},{part(self.lifespan[1], d.lifespan[1])}",
            f"{part(self.liveliness, d.liveliness)},{part(self.lease[0], d.lease[0])},{part(self.lease[1], d.lease[1])}",
        ))


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def strip_slashes(name: str) -> str:
    """The name without one leading and one trailing ``/`` (rmw_zenoh's ``strip_slashes``)."""
    start = 1 if name.startswith("/") else 0
    end = len(name) - 1 if name.endswith("/") and len(name) > start else len(name)
    return name[start:end]


def dds_type_name(msgtype: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_`` (the type as CDR names it)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def data_key(domain: int, topic: str, type_name: str, type_hash: str) -> str:
    """rmw_zenoh's key of a topic: ``0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_...``."""
    return f"{validate_domain(domain)}/{strip_slashes(topic)}/{type_name}/{type_hash}"


def bridge_key(topic: str) -> str:
    """zenoh-plugin-ros2dds's key of a topic: the name without its leading ``/``."""
    return strip_slashes(topic)


def liveliness_prefix(domain: int) -> str:
    """Every token of one domain: ``@ros2_lv/<domain>/**``."""
    return f"{ADMIN_SPACE}/{validate_domain(domain)}/**"


def gid_of(token: str) -> bytes:
    """An entity's GID: XXH3-128 of its liveliness key, the low 64 bits then the high, each little-endian."""
    import xxhash

    h = xxhash.xxh3_128_intdigest(token.encode())
    return (h & 0xFFFF_FFFF_FFFF_FFFF).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


@dataclass(frozen=True)
class NodeInfo:
    """A ROS 2 node as rmw_zenoh announces it; ``zid`` is the Zenoh session id's text."""

    domain: int
    zid: str
    node_id: int
    name: str
    namespace: str = "/"
    enclave: str = "/"

    def token(self) -> str:
        return "/".join((ADMIN_SPACE, str(validate_domain(self.domain)), self.zid, str(self.node_id), str(self.node_id), "NN",
                         mangle(self.enclave), mangle(self.namespace), mangle(self.name)))


@dataclass(frozen=True)
class EntityInfo:
    """A publisher (``MP``), subscription (``MS``), service server (``SS``) or client (``SC``) of a node."""

    node: NodeInfo
    entity_id: int
    kind: str
    topic: str  # fully qualified: /robot1/odom (a service's name for SS and SC)
    type_name: str  # nav_msgs::msg::dds_::Odometry_
    type_hash: str  # RIHS01_... or TypeHashNotSupported
    qos: Qos = Qos()

    def __post_init__(self) -> None:
        if self.kind not in ENTITY_KINDS:
            raise ValueError(f"entity kind must be one of {', '.join(ENTITY_KINDS)}, got {self.kind!r}")

    def token(self) -> str:
        n = self.node
        return "/".join((ADMIN_SPACE, str(validate_domain(n.domain)), n.zid, str(n.node_id), str(self.entity_id), self.kind,
                         mangle(n.enclave), mangle(n.namespace), mangle(n.name), mangle(self.topic), mangle(self.type_name),
                         mangle(self.type_hash), self.qos.token()))

    def key(self) -> str:
        return data_key(self.node.domain, self.topic, self.type_name, self.type_hash)

    def gid(self) -> bytes:
        return gid_of(self.token())


class Attachment(NamedTuple):
    sequence: int
    source_ns: int  # ns since the Unix epoch, the publisher's clock
    gid: bytes


class AttachmentError(ValueError):
    """A sample whose attachment is not rmw_zenoh's; ``reason`` names what is wrong."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def pack_attachment(sequence: int, source_ns: int, gid: bytes) -> bytes:
    if len(gid) != GID_BYTES:
        raise ValueError(f"a GID has {GID_BYTES} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(sequence, source_ns, GID_BYTES, gid)


def parse_attachment(data: bytes | None) -> Attachment:
    """The attachment of one sample; AttachmentError with the reason (``no_attachment``,
    ``attachment_size``, ``attachment_gid_length``, ``attachment_sequence``)."""
    if data is None or len(data) == 0:
        raise AttachmentError("no_attachment")
    if len(data) < ATTACHMENT_BYTES:
        raise AttachmentError("attachment_size")
    seq, ts, n, gid = _ATTACHMENT.unpack_from(data)
    if n != GID_BYTES:
        raise AttachmentError("attachment_gid_length")
    if seq < 1:
        raise AttachmentError("attachment_sequence")
    return Attachment(seq, ts, gid)


def validate_domain(domain: object) -> int:
    """``domain`` if it is a ROS_DOMAIN_ID (0..232), else ValueError."""
    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= DOMAIN_MAX:
        raise ValueError(f"domain must be an integer in 0..{DOMAIN_MAX}, got {domain!r}")
    return domain


_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
MAX_NAME = 200


def check_namespace_template(template: str) -> str:
    """A namespace template such as ``robot{i}`` or ``/fleet/r{i}``; ValueError naming what is wrong."""
    if "{i}" not in template:
        raise ValueError(f"namespace template {template!r} has no {{i}} (each robot needs its own namespace, e.g. 'robot{{i}}')")
    namespace_of(template, 1)
    return template


def namespace_of(template: str, i: int) -> str:
    """Robot i's namespace, fully qualified: ``robot{i}`` -> ``/robot1``; ValueError for a name ROS refuses."""
    text = template.replace("{i}", str(i))
    if "{" in text or "}" in text:
        raise ValueError(f"namespace template {template!r}: only {{i}} may stand in braces")
    name = "/" + text.strip("/")
    if len(name) > MAX_NAME or not all(_TOKEN.fullmatch(part) for part in name[1:].split("/")):
        raise ValueError(f"namespace {name!r} (from {template!r}) is not a ROS 2 name: tokens of letters, digits and _, "
                         "not starting with a digit, separated by /")
    return name


def fully_qualified(namespace: str, name: str) -> str:
    """``/robot1`` + ``odom`` -> ``/robot1/odom``; a name starting with ``/`` is absolute."""
    if name.startswith("/"):
        return name
    return ("" if namespace == "/" else namespace.rstrip("/")) + "/" + name
