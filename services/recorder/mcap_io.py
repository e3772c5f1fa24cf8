"""MCAP files of Zenoh samples: one channel per key, payload bytes untouched.

Per message: log_time = receive time (ns; in `fsd sim` recordings the simulated receive time), publish_time =
header.stamp (measurement time on the global base), sequence = header.seq (low 32 bits). Channel metadata keeps
the message type and schema version, so a recording is self-describing.

Crash safety: the sink closes a chunk every `chunk_bytes` (live also every `flush_interval_s`) and hands it to
the OS at once, so a killed recorder loses only the chunk it was filling. A recording that was never closed is
read up to its last complete chunk (services/recorder/unclosed.py) with a one-line warning; a file that is no
recording at all raises `RecordingError` (one line from the CLI, exit 2).
"""

from __future__ import annotations

import json
import os
import struct
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import IO, BinaryIO

from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE, SeekingReader
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

from schemas import SchemaError, keys, peek_header
from services.common.errors import InputError
from services.common.record import Record
from services.recorder.unclosed import MAGIC, RECORD_HEAD, Truncation, scan

ENCODING = "msgpack"
PROFILE = "fsd"
CHUNK_BYTES = 256 * 1024  # uncompressed bytes per chunk (fsd bench recorder: as small as the files, faster than 1 MiB)
MESSAGE_OVERHEAD = 31  # bytes of an MCAP message record besides its payload


class RecordingError(InputError):
    """The file is no readable recording: missing, a directory, empty, not MCAP, cut inside its header."""



class McapSink:
    """Writes Records; opens channels and schemas on first use of a key.

    A chunk is closed and flushed to the OS once it holds `chunk_bytes`, or once its first message is
    `flush_interval_s` old (live recording: bounds what a crash loses at low rates; checked on `write` and on
    `tick`). With `fsync` the closed chunks are also forced to the disk (power loss), at most once per
    flush_interval_s (every chunk without one), so the sync costs nothing at high data rates.
    """

    def __init__(self, out: str | os.PathLike | BinaryIO, compression: str = "lz4", metadata: dict | None = None,
                 chunk_bytes: int = CHUNK_BYTES, flush_interval_s: float | None = None, fsync: bool = False,
                 clock: Callable[[], int] = time.monotonic_ns):
        self._own = isinstance(out, (str, os.PathLike))
        self._f: IO[bytes] = open(out, "wb") if self._own else out  # noqa: SIM115
        # the sink closes the chunks itself (and flushes them); the writer's own limit is only a backstop
        self._w = Writer(self._f, chunk_size=2 * chunk_bytes, compression=CompressionType[compression.upper()])
        self.chunk_bytes = chunk_bytes
        self.interval_ns = None if flush_interval_s is None else int(flush_interval_s * 1e9)
        self.fsync = fsync
        self._clock = clock
        self._open_bytes = 0  # in the chunk being filled
        self._open_since = 0  # clock() at its first message
        self._synced = clock()  # the last fsync
        self._unsynced = False  # chunks flushed since
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.count = 0
        self.chunks = 0
        self.syncs, self.sync_s = 0, 0.0  # fsyncs and the time they took
        self._w.start(profile=PROFILE, library="fsd-fusion")
        if metadata:
            self._w.add_metadata("fsd", {k: str(v) for k, v in metadata.items()})
        self._f.flush()  # the header at once: a recorder killed before its first chunk leaves an MCAP file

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
        if not self._open_bytes and self.interval_ns is not None:
            self._open_since = self._clock()
        self._open_bytes += len(rec.payload) + MESSAGE_OVERHEAD
        if self._open_bytes >= self.chunk_bytes:
            self.flush()
        elif self.interval_ns is not None:
            self.tick()

    def write_all(self, recs: Iterable[Record]) -> None:
        for r in recs:
            self.write(r)

    def tick(self) -> None:
        """Close the open chunk once it is flush_interval_s old, fsync what is due (call it when idle, too)."""
        if self.interval_ns is None:
            return
        now = self._clock()
        if self._open_bytes and now - self._open_since >= self.interval_ns:
            self.flush()
        elif self._unsynced and now - self._synced >= self.interval_ns:
            self._sync(now)

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS; with fsync, to the disk when one is due."""
        if not self._open_bytes:
            return
        self._w.flush()
        self._open_bytes = 0
        self.chunks += 1
        self._unsynced = self.fsync
        now = self._clock() if self.fsync else 0
        if self.fsync and (self.interval_ns is None or now - self._synced >= self.interval_ns):
            self._sync(now)

    def _sync(self, now: int) -> None:
        t0 = time.perf_counter()
        os.fsync(self._f.fileno())
        self.sync_s += time.perf_counter() - t0
        self.syncs += 1
        self._synced, self._unsynced = now, False

    def close(self) -> None:
        self.chunks += bool(self._open_bytes)
        self._w.finish()
        self._f.flush()
        if self.fsync:
            self._sync(self._clock())
        if self._own:
            self._f.close()

    def __enter__(self) -> McapSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_WARNED: set[tuple[str, int]] = set()


def warn_truncated(t: Truncation) -> None:
    """The default report of a cut recording: one line on stderr, once per process for the same file."""
    if (t.path, t.size) not in _WARNED:
        _WARNED.add((t.path, t.size))
        print(f"fsd: warning: {t}", file=sys.stderr, flush=True)


@dataclass(frozen=True, slots=True)
class Layout:
    """How to read a recording: its summary (the file's own, or rebuilt from its complete chunks)."""

    path: str
    summary: Summary
    truncation: Truncation | None  # None: the file was closed


def open_recording(path: str | os.PathLike) -> Layout:
    """Check that path is an MCAP recording and index it; RecordingError names the file and the problem."""
    name = os.fspath(path)
    try:
        f = open(name, "rb")  # noqa: SIM115
    except FileNotFoundError:
        raise RecordingError(f"{name}: no such recording") from None
    except IsADirectoryError:
        raise RecordingError(f"{name}: a directory, not an MCAP recording") from None
    except OSError as e:
        raise RecordingError(f"{name}: cannot be read ({e.strerror or e})") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(len(MAGIC) + RECORD_HEAD)
        if not head:
            raise RecordingError(f"{name}: an empty file, not an MCAP recording")
        if not MAGIC.startswith(head[: len(MAGIC)]):
            raise RecordingError(f"{name}: not an MCAP recording (it starts with {head[:len(MAGIC)]!r})")
        header_end = size + 1
        if len(head) == len(MAGIC) + RECORD_HEAD:
            if head[len(MAGIC)] != Opcode.HEADER:
                raise RecordingError(f"{name}: damaged MCAP header (no header record after the magic)")
            header_end = len(head) + struct.unpack_from("<Q", head, len(MAGIC) + 1)[0]
        if header_end > size:
            raise RecordingError(f"{name}: cut inside its MCAP header ({size} bytes), nothing recorded")
        closed = _closed_summary(f, size)
        if closed is not None:
            return Layout(name, closed, None)
        found, cut = scan(f, size, header_end, name)
        return Layout(name, found, cut)


def _closed_summary(f: BinaryIO, size: int) -> Summary | None:
    """The summary of a closed file (end magic, footer and summary CRC intact; empty if it has none)."""
    tail = FOOTER_SIZE + len(MAGIC)
    if size < len(MAGIC) + tail:
        return None
    f.seek(size - tail)
    end = f.read(tail)
    opcode, length, start, _, crc = struct.unpack_from("<BQQQI", end)
    if end[-len(MAGIC):] != MAGIC or opcode != Opcode.FOOTER or length != FOOTER_SIZE - RECORD_HEAD:
        return None
    if start == 0:
        return Summary()  # closed without a summary: read linearly
    if not len(MAGIC) < start <= size - tail:
        return None
    f.seek(start)
    if crc and zlib.crc32(end[:FOOTER_SIZE - 4], zlib.crc32(f.read(size - tail - start))) != crc:
        return None
    f.seek(0)
    try:
        return SeekingReader(f).get_summary()
    except Exception:  # a summary that does not parse: read the file as an unclosed one
        return None


class _Indexed(SeekingReader):
    """The library's reader (log-time merge of the chunks) over the summary open_recording found."""

    def __init__(self, stream: IO[bytes], summary: Summary) -> None:
        super().__init__(stream, validate_crcs=True)  # a damaged chunk is an error, never garbage records
        self._found = summary

    def get_summary(self) -> Summary:
        return self._found


def read_records(path: str | os.PathLike, topics: Iterable[str] | None = None,
                 on_truncated: Callable[[Truncation], None] | None = warn_truncated) -> Iterator[Record]:
    """Records in log-time order (the order they were received).

    The file is checked at once (RecordingError). Of a recording that was never closed, the records of its
    complete chunks; the cut is reported to on_truncated first (default: one warning line on stderr).
    """
    layout = open_recording(path)
    if layout.truncation is not None and on_truncated is not None:
        on_truncated(layout.truncation)
    return _records(layout, list(topics) if topics else None)


def _records(layout: Layout, topics: list[str] | None) -> Iterator[Record]:
    if layout.truncation is not None and not layout.summary.chunk_indexes:
        return  # (with no chunk index the library reads linearly: right for a closed file only)
    with open(layout.path, "rb") as f:
        it = _Indexed(f, layout.summary).iter_messages(topics=topics, log_time_order=True)
        while True:
            try:
                _, channel, msg = next(it)
            except StopIteration:
                return
            except Exception as e:  # a chunk damaged inside a closed file
                raise RecordingError(f"{layout.path}: damaged recording ({type(e).__name__}: {e})") from None
            yield Record(channel.topic, msg.data, msg.publish_time, msg.log_time, msg.sequence)


def read_metadata(path: str | os.PathLike, name: str = "fsd") -> dict[str, str]:
    """The recording's metadata record `name` (McapSink's `metadata`: what made it, e.g. `fsd sim`'s track, laps,
    seed, mission, driver); {} without one. A closed file: from its summary's index; an unclosed one: the records
    before its first chunk (McapSink writes the metadata there)."""
    from mcap.reader import StreamReader
    from mcap.records import Chunk, Metadata

    layout = open_recording(path)
    with open(layout.path, "rb") as f:
        if layout.summary.metadata_indexes:
            try:
                for meta in _Indexed(f, layout.summary).iter_metadata():
                    if meta.name == name:
                        return dict(meta.metadata)
            except Exception:  # a damaged index: the linear read below
                f.seek(0)
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=True).records:
                if isinstance(rec, Metadata) and rec.name == name:
                    return dict(rec.metadata)
                if isinstance(rec, Chunk):
                    break
        except Exception:  # cut or damaged before the first chunk: no metadata
            pass
    return {}


def record_from_sample(key: str, payload: bytes, recv_ns: int) -> Record:
    """Build a Record from a received payload; an undecodable header keeps stamp = receive time."""
    try:
        h = peek_header(payload, key)
        return Record(key, payload, h.stamp, recv_ns, h.seq)
    except SchemaError:
        return Record(key, payload, recv_ns, recv_ns, 0)


def summary(path: str | os.PathLike, on_truncated: Callable[[Truncation], None] | None = warn_truncated
            ) -> dict[str, dict]:
    """Per key: count, rate, time span, seq gaps (from the records themselves)."""
    stats: dict[str, dict] = {}
    last_seq: dict[str, int] = {}
    for r in read_records(path, on_truncated=on_truncated):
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
