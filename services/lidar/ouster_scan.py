"""Assemble decoded lidar packets (ColumnBlocks) into complete H x W scans, one per frame_id.

A packet with a newer frame id finishes the scan in progress. Columns never received stay invalid (zero data,
status 0) and are counted as missing; repeated columns are ignored; packets of an older frame (reordered,
late) are dropped. A frame id far behind the current one (sensor restart) starts a new scan instead of being
dropped forever. Frame ids are u16 and wrap.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from services.lidar.ouster_meta import SensorInfo
from services.lidar.ouster_packets import ColumnBlock

# A frame id at most this many frames behind the current one is "stale"; further behind means a restart.
STALE_WINDOW = 16
COUNTER_KEYS = ("packets", "scans", "incomplete_scans", "missing_columns", "invalid_columns",
                "duplicate_columns", "duplicate_packets", "stale_packets", "frame_restarts",
                "bad_measurement_id", "crc_errors")


@dataclass(eq=False)
class LidarScan:
    """One frame, staggered (column c = measurement id c). Pixel arrays (H, W); column arrays (W,)."""

    frame_id: int
    range: np.ndarray  # u32 mm, 0 = no return
    reflectivity: np.ndarray  # u16
    signal: np.ndarray  # u16 (zeros for profiles without signal)
    near_ir: np.ndarray  # u16
    timestamp: np.ndarray  # u64 ns, sensor clock; 0 where missing
    encoder: np.ndarray  # u32
    status: np.ndarray  # u32 column status; 0 where missing
    valid: np.ndarray  # bool, column received and valid
    expected: np.ndarray | None = None  # bool (W,), the columns of the sensor's column_window; None = all
    range2: np.ndarray | None = None  # a dual profile's second return (u32 mm, u16, u16); None otherwise
    reflectivity2: np.ndarray | None = None
    signal2: np.ndarray | None = None

    @property
    def missing_columns(self) -> int:
        """Columns of the column window that were not received (or invalid)."""
        missing = ~self.valid if self.expected is None else self.expected & ~self.valid
        return int(missing.sum())

    @property
    def complete(self) -> bool:
        return self.missing_columns == 0

    @property
    def first_timestamp_ns(self) -> int:
        ts = self.timestamp[self.valid]
        return int(ts.min()) if ts.size else 0

    @classmethod
    def empty(cls, frame_id: int, h: int, w: int, expected: np.ndarray | None = None) -> LidarScan:
        return cls(frame_id=frame_id, expected=expected,
                   range=np.zeros((h, w), np.uint32), reflectivity=np.zeros((h, w), np.uint16),
                   signal=np.zeros((h, w), np.uint16), near_ir=np.zeros((h, w), np.uint16),
                   timestamp=np.zeros(w, np.uint64), encoder=np.zeros(w, np.uint32),
                   status=np.zeros(w, np.uint32), valid=np.zeros(w, bool))


class ScanAssembler:
    """Feed ColumnBlocks with `add`; it returns the scans that they finished. `flush` ends the last one.

    A frame's blocks are kept as they come and copied into the scan once, when it finishes (one vectorised
    gather per field instead of one per packet); a repeated column keeps its first arrival."""

    def __init__(self, info: SensorInfo) -> None:
        self.h, self.w = info.pixels_per_column, info.columns_per_frame
        self.expected = info.window_mask()
        self.counters: Counter[str] = Counter(dict.fromkeys(COUNTER_KEYS, 0))
        self._frame: int | None = None
        self._blocks: list[ColumnBlock] = []

    def add(self, block: ColumnBlock) -> list[LidarScan]:
        self.counters["packets"] += 1
        if block.crc_ok is False:
            self.counters["crc_errors"] += 1
            return []
        if block.range.shape[0] != self.h:
            raise ValueError(f"block has {block.range.shape[0]} pixels per column, assembler expects {self.h}")
        done: list[LidarScan] = []
        fid = block.frame_id
        if self._frame is not None and fid != self._frame:
            behind = (self._frame - fid) % 65536
            if behind <= STALE_WINDOW:
                self.counters["stale_packets"] += 1
                return []
            if behind < 32768:  # far behind: the sensor restarted its frame counter
                self.counters["frame_restarts"] += 1
            done.append(self._finish())
        self._frame = fid
        in_range = block.measurement_id < self.w
        self.counters["invalid_columns"] += int(len(block.valid) - np.count_nonzero(block.valid))
        self.counters["bad_measurement_id"] += int(np.count_nonzero(block.valid & ~in_range))
        self._blocks.append(block)
        return done

    def flush(self) -> LidarScan | None:
        return self._finish() if self._frame is not None else None

    def _finish(self) -> LidarScan:
        assert self._frame is not None
        scan = LidarScan.empty(self._frame, self.h, self.w, self.expected)
        blocks, self._blocks, self._frame = self._blocks, [], None
        self._fill(scan, blocks)
        missing = scan.missing_columns
        self.counters["scans"] += 1
        self.counters["missing_columns"] += missing
        if missing:
            self.counters["incomplete_scans"] += 1
        return scan

    def _fill(self, scan: LidarScan, blocks: list[ColumnBlock]) -> None:
        """Copy every block's valid, first-seen columns into the scan and count the duplicates."""
        mid = np.concatenate([b.measurement_id for b in blocks]).astype(np.int64)
        valid = np.concatenate([b.valid for b in blocks])
        packet = np.repeat(np.arange(len(blocks)), [len(b.valid) for b in blocks])
        take = valid & (mid < self.w)
        taken = np.flatnonzero(take)
        _, first = np.unique(mid[taken], return_index=True)  # the first arrival of each column
        cols = taken[np.sort(first)]
        self.counters["duplicate_columns"] += int(len(taken) - len(cols))
        n_take = np.bincount(packet[taken], minlength=len(blocks))
        n_keep = np.bincount(packet[cols], minlength=len(blocks))
        self.counters["duplicate_packets"] += int(((n_take > 0) & (n_keep == 0)).sum())
        if len(cols) == 0:
            return
        m = mid[cols]
        # the usual frame: every column once, in order (a run of columns): one concatenation straight into place
        run = len(cols) == len(mid) and int(m[-1]) - int(m[0]) == len(m) - 1 and bool(np.all(np.diff(m) == 1))

        def put(target: np.ndarray, field: str) -> None:
            parts = [getattr(b, field) for b in blocks]
            if run:
                np.concatenate(parts, axis=-1, out=target[..., int(m[0]):int(m[-1]) + 1])
            else:
                target[..., m] = np.concatenate(parts, axis=-1)[..., cols]

        for name in ("range", "reflectivity", "near_ir", "timestamp", "encoder", "status"):
            put(getattr(scan, name), name)
        if blocks[0].signal is not None:
            put(scan.signal, "signal")
        if blocks[0].range2 is not None:
            shape = scan.range.shape
            scan.range2, scan.reflectivity2, scan.signal2 = (
                np.zeros(shape, np.uint32), np.zeros(shape, np.uint16), np.zeros(shape, np.uint16))
            for name in ("range2", "reflectivity2", "signal2"):
                put(getattr(scan, name), name)
        scan.valid[m] = True
