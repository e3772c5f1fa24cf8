"""MCAP files of Zenoh samples: one channel per key, payload bytes untouched.

Per message: log_time = receive time (ns; in `fsd sim` recordings the simulated receive time), publish_time =
header.stamp (measurement time on the global base), sequence = header.seq (low 32 bits). Channel metadata keeps
the message type and schema version, so a recording is self-describing.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import IO, BinaryIO

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from schemas import SchemaError, keys, peek_header

ENCODING = "msgpack"
PROFILE = "fsd"


@dataclass(slots=True)
class Record:
    key: str
    payload: bytes
    stamp: int
    log_time: int
    seq: int = 0


class McapSink:
    """Writes Records; opens channels and schemas on first use of a key."""

    def __init__(self, out: str | os.PathLike | BinaryIO, compression: str = "lz4", metadata: dict | None = None):
        self._own = isinstance(out, (str, os.PathLike))
        self._f: IO[bytes] = open(out, "wb") if self._own else out  # noqa: SIM115
        self._w = Writer(self._f, compression=CompressionType[compression.upper()])
        self._w.start(profile=PROFILE, library="fsd-fusion")
        if metadata:
            self._w.add_metadata("fsd", {k: str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.count = 0

    def _channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            cls = keys.type_for(key)
            tname = cls.__name__ if cls else "unknown"
            sid = self._schemas.get(tname)
            if sid is None:
                fields = [[n, k.name] for n, k in cls.kinds()] if cls else []
                sid = self._w.register_schema(
                    name=f"fsd.{tname}", encoding=ENCODING,
                    data=json.dumps({"type": tname, "version": cls.VERSION if cls else 0, "fields": fields}).encode(),
                )
                self._schemas[tname] = sid
            cid = self._w.register_channel(topic=key, message_encoding=ENCODING, schema_id=sid)
            self._channels[key] = cid
        return cid

    def write(self, rec: Record) -> None:
        self._w.add_message(
            self._channel(rec.key), log_time=rec.log_time, data=rec.payload, publish_time=rec.stamp,
            sequence=rec.seq & 0xFFFFFFFF,
        )
        self.count += 1

    def write_all(self, recs: Iterable[Record]) -> None:
        for r in recs:
            self.write(r)

    def close(self) -> None:
        self._w.finish()
        if self._own:
            self._f.close()

    def __enter__(self) -> McapSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_records(path: str | os.PathLike, topics: Iterable[str] | None = None) -> Iterator[Record]:
    """Records in log-time order (the order they were received)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, channel, msg in reader.iter_messages(topics=list(topics) if topics else None, log_time_order=True):
            yield Record(channel.topic, msg.data, msg.publish_time, msg.log_time, msg.sequence)


def record_from_sample(key: str, payload: bytes, recv_ns: int) -> Record:
    """Build a Record from a received payload; an undecodable header keeps stamp = receive time."""
    try:
        h = peek_header(payload, key)
        return Record(key, payload, h.stamp, recv_ns, h.seq)
    except SchemaError:
        return Record(key, payload, recv_ns, recv_ns, 0)


def summary(path: str | os.PathLike) -> dict[str, dict]:
    """Per key: count, rate, time span, seq gaps (from the records themselves)."""
    stats: dict[str, dict] = {}
    last_seq: dict[str, int] = {}
    for r in read_records(path):
        s = stats.setdefault(r.key, {"count": 0, "first_stamp": r.stamp, "last_stamp": r.stamp, "seq_gaps": 0,
                                     "seq_repeats": 0, "bytes": 0})
        s["count"] += 1
        s["bytes"] += len(r.payload)
        s["first_stamp"] = min(s["first_stamp"], r.stamp)
        s["last_stamp"] = max(s["last_stamp"], r.stamp)
        prev = last_seq.get(r.key)
        if prev is not None:
            if r.seq > prev + 1:
                s["seq_gaps"] += r.seq - prev - 1
            elif r.seq <= prev:
                s["seq_repeats"] += 1
        last_seq[r.key] = max(r.seq, prev if prev is not None else r.seq)
    for s in stats.values():
        span = (s["last_stamp"] - s["first_stamp"]) / 1e9
        s["span_s"] = span
        s["rate_hz"] = (s["count"] - 1) / span if span > 0 else 0.0
    return stats
