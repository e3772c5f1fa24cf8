"""`fsd import ros2 BAG --map MAP.toml -o run.mcap`: a ROS 2 bag (sqlite3 or MCAP storage, CDR; rosbags'
reader) as a recording of this project's keys, which `fsd eval`, `fsd process`, `fsd view` and the exports
read like any other.

The map file (services.ros2.mapfile) says which topic is which sensor; each message becomes that sensor's
schema message (services.ros2.from_ros) stamped with its header stamp (ROS time, i.e. Unix, turned into GPS ns;
or GPS as it is: `time = "gps"`). The ENU origin (the map's, else the first message of an `enu_ref` topic, else
gnss1's first fix, as the ins takes it) is written on fsd/ref/enu at the start and every second, and every fix's
enu is relative to it. A mapped topic missing from the bag, or of a type its sensor does not take, is an
InputError naming it; a message that does not convert is counted per topic with its reason, and a topic none of
whose messages converted is an InputError too. Bag topics the map does not name are left out (listed).
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader, AnyReaderError

from schemas import encode, keys
from schemas.codec import Message
from services.common.errors import InputError
from services.common.geodesy import EnuFrame
from services.common.record import Record
from services.common.timebase import NS_PER_S, unix_to_gps_ns
from services.foxglove.inputs import check_output
from services.recorder.mcap_io import McapSink
from services.ros2 import from_ros
from services.ros2 import types as t
from services.ros2.mapfile import MapError, MapFile, TopicMap

ENU_REF_PERIOD_NS = NS_PER_S  # as the ins publishes it


class BagError(InputError):
    """The bag cannot be read (missing, no ROS 2 bag, damaged)."""


@dataclass
class ImportResult:
    path: str
    records: Counter = field(default_factory=Counter)  # per key written
    messages: Counter = field(default_factory=Counter)  # per mapped topic read
    rejected: Counter = field(default_factory=Counter)  # per topic: messages that did not convert
    empty: Counter = field(default_factory=Counter)  # per topic: messages that carry nothing (no fix, error frames)
    reasons: dict[str, str] = field(default_factory=dict)  # per topic: the first rejection's reason
    unmapped: list[str] = field(default_factory=list)  # bag topics the map does not name
    origin_lla: tuple[float, float, float] | None = None
    overrides: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict:
        return {"output": self.path, "records": dict(sorted(self.records.items())),
                "messages": dict(sorted(self.messages.items())), "rejected": dict(self.rejected),
                "empty": dict(self.empty), "reasons": self.reasons, "unmapped": self.unmapped,
                "origin_lla_rad": list(self.origin_lla) if self.origin_lla else None,
                "config_overrides": self.overrides}


def _open(bag: str | os.PathLike) -> AnyReader:
    path = Path(bag)
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        reader = AnyReader([path], default_typestore=t.store())
        reader.open()
    except (AnyReaderError, OSError, ValueError) as e:
        raise BagError(f"{path}: not a readable ROS 2 bag ({e})") from None
    return reader


def _connections(reader: AnyReader, mapf: MapFile, bag: str) -> dict[str, list[Any]]:
    """Mapped topic -> its connections; a mapped topic not in the bag, or of a type its sensor does not take,
    is a MapError naming it."""
    by_topic: dict[str, list[Any]] = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    out = {}
    for topic, tm in mapf.topics.items():
        conns = by_topic.get(topic)
        if not conns:
            raise MapError(f"{mapf.path}: topic {topic} is not in {bag} (it has {', '.join(sorted(by_topic))})")
        for c in conns:
            if c.msgtype not in tm.types:
                raise MapError(f"{mapf.path}: topic {topic} is {c.msgtype}: sensor {tm.sensor} takes "
                               f"{' or '.join(tm.types)}")
        out[topic] = conns
    return out


class _Stamper:
    def __init__(self, time_base: str) -> None:
        self.to_gps = unix_to_gps_ns if time_base == "unix" else int

    def __call__(self, ros: Any, bag_ns: int) -> tuple[int, float]:
        """(the message's stamp in GPS ns, its header stamp in s); a zero header stamp: the bag's time."""
        h = getattr(ros, "header", None)
        ns = t.stamp_ns(h) if h is not None else 0
        return self.to_gps(ns or bag_ns), (ns or bag_ns) / 1e9


def _origin(reader: AnyReader, mapf: MapFile, conns: dict[str, list[Any]]) -> tuple[float, float, float] | None:
    if mapf.origin_lla is not None:
        return mapf.origin_lla
    for sensor in ("enu_ref", "gnss1"):
        for tm in mapf.sensor_topics(sensor):
            for conn, _, raw in reader.messages(connections=conns[tm.topic]):
                o = from_ros.fix_origin(reader.deserialize(raw, conn.msgtype))
                if o is not None:
                    return o
    return None


class _Converter:
    """Bag messages -> schema messages, per the map."""

    def __init__(self, mapf: MapFile, origin: tuple[float, float, float] | None) -> None:
        self.enu = EnuFrame(*origin) if origin is not None else None
        self.stamper = _Stamper(mapf.time_base)

    def convert(self, tm: TopicMap, ros: Any, bag_ns: int) -> Message | None:
        stamp, header_s = self.stamper(ros, bag_ns)
        s = tm.sensor
        if s == "imu":
            return from_ros.imu(ros, stamp, tm.rotation)
        if s in ("gnss1", "gnss2"):
            return from_ros.gnss_fix(ros, stamp, int(s[-1]), self.enu, tm.pos_std)
        if s == "heading":
            return from_ros.heading(ros, stamp, tm.std)
        if s == "correvit":
            return from_ros.optical_velocity(ros, stamp, tm.rotation)
        if s == "wheels":
            return from_ros.wheel_speeds(ros, stamp, tm.joints)
        if s == "steering":
            return from_ros.steering_angle(ros, stamp, tm.joints)
        if s == "brakes":
            return from_ros.brake_pressure(ros, stamp, tm.joints)
        if s == "lidar":
            return from_ros.point_cloud(ros, stamp, tm.rotation, header_s)
        if s in ("ouster_lidar", "ouster_imu"):
            return from_ros.ouster_packet(ros, stamp, tm.topic)
        if s == "ouster_metadata":
            return from_ros.ouster_metadata(ros, stamp, tm.topic)
        if s == "can":
            return from_ros.can_frame(ros, stamp, tm.bus or "")
        if s == "truth":
            return from_ros.truth_state(ros, stamp)
        return None  # enu_ref: the origin, written on its own


def _records(reader: AnyReader, mapf: MapFile, conns: dict[str, list[Any]], res: ImportResult) -> Iterator[Record]:
    origin = _origin(reader, mapf, conns)
    res.origin_lla = origin
    conv = _Converter(mapf, origin)
    topic_of = {c.id: topic for topic, cs in conns.items() for c in cs}
    seq: Counter = Counter()
    next_ref: int | None = None
    wanted = [c for cs in conns.values() for c in cs]
    for conn, bag_ns, raw in reader.messages(connections=wanted):
        tm = mapf.topics[topic_of[conn.id]]
        res.messages[tm.topic] += 1
        try:
            msg = conv.convert(tm, reader.deserialize(raw, conn.msgtype), bag_ns)
        except (from_ros.ConvertError, AnyReaderError, ValueError) as e:
            res.rejected[tm.topic] += 1
            res.reasons.setdefault(tm.topic, str(e))
            continue
        if msg is None:
            if tm.sensor != "enu_ref":
                res.empty[tm.topic] += 1
            continue
        stamp, log_time = msg.header.stamp, conv.stamper.to_gps(bag_ns)
        if origin is not None and (next_ref is None or stamp >= next_ref):
            ref = from_ros.enu_reference(*origin, stamp)
            yield _record(keys.ENU_REF.key(), ref, seq, log_time, res)
            next_ref = stamp + ENU_REF_PERIOD_NS
        yield _record(tm.key, msg, seq, log_time, res)


def _record(key: str, msg: Message, seq: Counter, log_time: int, res: ImportResult) -> Record:
    msg.header.seq = seq[key]
    seq[key] += 1
    res.records[key] += 1
    return Record(key, encode(msg, key), msg.header.stamp, log_time, msg.header.seq)


def import_bag(bag: str | os.PathLike, mapf: MapFile, out: str | os.PathLike, force: bool = False) -> ImportResult:
    """Read the bag's mapped topics into a recording at out."""
    path = check_output(out, force)
    reader = _open(bag)
    res = ImportResult(str(path), overrides=mapf.overrides)
    try:
        conns = _connections(reader, mapf, str(bag))
        res.unmapped = sorted({c.topic for c in reader.connections} - set(conns))
        meta = {"source": "fsd import ros2", "bag": str(bag), "map": mapf.path,
                "config_overrides": json.dumps(mapf.overrides)}
        with McapSink(path, metadata=meta) as sink:
            sink.write_all(_records(reader, mapf, conns, res))
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    finally:
        reader.close()
    dead = [tp for tp in conns if res.messages[tp] and res.rejected[tp] == res.messages[tp]]
    if dead:
        path.unlink(missing_ok=True)
        tp = dead[0]
        raise MapError(f"{mapf.path}: topic {tp}: none of its {res.messages[tp]} messages converted: "
                       f"{res.reasons[tp]}")
    return res
