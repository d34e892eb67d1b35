"""rmw_zenoh's wire conventions: how a ROS 2 node running ``rmw_zenoh_cpp`` names, finds and reads a topic on zenoh
(no zenoh session here, no I/O; ``aerotwin.viewer.ros2`` publishes with them).

Written from rmw_zenoh's design document and its ``liveliness_utils.cpp`` / ``attachment_helpers.cpp`` /
``rmw_publisher_data.cpp`` (Jazzy and Rolling, zenoh 1.x):

- **Data key** of a topic: ``<domain_id>/<topic without its leading and trailing '/'>/<DDS type name>/<type hash>``,
  e.g. ``0/city/map/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_9198…``. The type hash is RIHS01 (REP 2011), the
  same string rosbag2 stores; ``rosbags`` computes it from the message definitions.
- **Liveliness tokens** make the ROS graph see an entity (``ros2 topic list``, matching): a node
  ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node name>`` and a publisher
  ``@ros2_lv/<domain>/<zid>/<nid>/<id>/MP/<enclave>/<namespace>/<node name>/<topic>/<DDS type>/<hash>/<qos>``, every
  name with its '/' as '%' (the root namespace and enclave ``/`` are ``%``). No part may be empty.
- **QoS** in a token: ``reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,lifespan_ns:
  liveliness,lease_s,lease_ns``, each number written only where it differs from rmw's default profile (reliable,
  volatile, keep last, depth 10, the rest unset); rmw's enums: reliable 1 / best effort 2, transient local 1 /
  volatile 2, keep last 1 / keep all 2.
- **Payload**: the message in CDR with its 4-byte encapsulation header (``00 01 00 00``: CDR, little-endian).
- **Attachment** of every sample (a subscription drops a sample without one): zenoh's own serialization of
  (int64 sequence number from 1, int64 source time in ns, the 16-byte publisher GID as a sequence: its length
  16 as LEB128, then the bytes). rmw_zenoh derives the GID from the token with XXH3-128; any 16 bytes unique to the
  publisher serve (it only tells publishers apart), so here it is BLAKE2b-128 of the token.
- A **transient local** publisher is a zenoh ``AdvancedPublisher`` with a cache of ``depth`` samples and publisher
  detection (a late transient-local subscription queries it), reliable ones with sporadic heartbeats every 0.5 s.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
SLASH = "%"
GID_SIZE = 16
HEARTBEAT_S = 0.5
"""rmw_zenoh's SAMPLE_MISS_DETECTION_HEARTBEAT_PERIOD (ms 500) of a reliable transient-local publisher."""

RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2


@dataclass(frozen=True)
class Qos:
    """The QoS of one ROS endpoint; the default is rmw's default profile."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    @property
    def transient_local(self) -> bool:
        return self.durability == TRANSIENT_LOCAL


DEFAULT_QOS = Qos()
LATCHED = Qos(durability=TRANSIENT_LOCAL, depth=1)
"""tf2's static broadcaster and a map server: reliable, transient local, keep last 1."""
TF = Qos(depth=100)
"""tf2_ros' TransformBroadcaster (DynamicBroadcasterQoS): reliable, volatile, keep last 100."""


def dds_type_name(msgtype: str) -> str:
    """'sensor_msgs/msg/PointCloud2' → 'sensor_msgs::msg::dds_::PointCloud2_' (the name ROS' typesupport gives)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    return name.replace("/", SLASH)


def demangle(name: str) -> str:
    return name.replace(SLASH, "/")


def data_key(domain: int, topic: str, msgtype: str, type_hash: str) -> str:
    return f"{int(domain)}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash}"


def qos_part(q: Qos) -> str:
    d = DEFAULT_QOS

    def v(x, default) -> str:
        return "" if x == default else str(x)

    return (f"{v(q.reliability, d.reliability)}:{v(q.durability, d.durability)}:"
            f"{v(q.history, d.history)},{v(q.depth, d.depth)}:,:,:,,")


def node_token(domain: int, zid: str, nid: int, namespace: str, node: str, enclave: str = "/") -> str:
    return "/".join([ADMIN_SPACE, str(int(domain)), zid, str(nid), str(nid), NODE, mangle(enclave), mangle(namespace),
                     mangle(node)])


def endpoint_token(domain: int, zid: str, nid: int, eid: int, kind: str, namespace: str, node: str, topic: str,
                   msgtype: str, type_hash: str, qos: Qos, enclave: str = "/") -> str:
    return "/".join([ADMIN_SPACE, str(int(domain)), zid, str(nid), str(eid), kind, mangle(enclave), mangle(namespace),
                     mangle(node), mangle(topic), dds_type_name(msgtype), type_hash, qos_part(qos)])


def gid(token: str) -> bytes:
    return hashlib.blake2b(token.encode(), digest_size=GID_SIZE).digest()


def attachment(seq: int, t_ns: int, gid_: bytes) -> bytes:
    """zenoh-serialized (int64, int64, [uint8; 16]): what rmw_zenoh's AttachmentData writes."""
    if len(gid_) != GID_SIZE:
        raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(gid_)}")
    return struct.pack("<qqB", int(seq), int(t_ns), GID_SIZE) + bytes(gid_)


def check_topic(topic: str) -> str:
    """A fully qualified ROS topic name (``/a/b_c``) or ValueError: zenoh keys refuse empty chunks and wildcards."""
    parts = topic.split("/")
    if not topic.startswith("/") or any(not p for p in parts[1:]) or any(c in topic for c in "*$?#%@ "):
        raise ValueError(f"not a ROS topic name: {topic!r}")
    for p in parts[1:]:
        if not (p[0].isalpha() or p[0] == "_") or not all(c.isalnum() or c == "_" for c in p):
            raise ValueError(f"not a ROS topic name: {topic!r} (each part: letters, digits, '_', not a digit first)")
    return topic


def ros_name(s: str) -> str:
    """A bus name (fleet, drone) as a ROS name token: anything but letters, digits and '_' becomes '_', and one
    that starts with a digit gets a leading '_' ("d0" stays "d0", "city-1" → "city_1", "7" → "_7")."""
    out = "".join(c if (c.isalnum() and c.isascii()) or c == "_" else "_" for c in s) or "_"
    return out if not out[0].isdigit() else "_" + out
