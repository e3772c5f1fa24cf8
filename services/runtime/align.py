"""Time alignment: hold a measurement until a reference stream covers its stamp.

A core that needs another stream at a measurement's stamp (the LiDAR's motion correction needs the state over
the sweep, SLAM the state at the scan, the viewer the pose at a cone message) must not extrapolate a state
that is merely late, nor give up on it: it offers the measurement here and processes it when the reference
(e.g. fsd/state) has reached its stamp. The wait is bounded and so is the queue; everything is measured on the
stamps (data time), never on the wall clock, so the same input gives the same releases and rejections live
and offline, whatever the transport's latency:

- `offer(stamp, item)`: queued in stamp order; released at once when the reference already covers it.
- `advance(ref_stamp)`: the reference stream reached ref_stamp; every queued item with stamp <= it is released.
- the wait expires for a queued item once a newer measurement arrives more than `max_wait_s` after it
  (reason "wait_expired": the reference is that late, or dead); when more than `max_queue` items wait, the
  oldest is rejected ("queue_full"); an item older than one already released is rejected ("out_of_order"), so
  the consumer sees its measurements in stamp order (unless `ordered` is off: then it is released at once).
- `flush()`: end of input: the items still waiting are rejected ("end_of_input").

Released and rejected items come back in a `Batch`; the core processes the first and counts the second with
their reasons (`ServiceCore.reject`).
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Generic, NamedTuple, TypeVar

T = TypeVar("T")
Out = TypeVar("Out")
NS_PER_S = 1_000_000_000
REASONS = ("wait_expired", "queue_full", "out_of_order", "end_of_input")


class AlignError(ValueError):
    """Bad alignment parameters."""


@dataclass(frozen=True)
class AlignParams:
    """max_wait_s: how long (in measurement time) a measurement may wait for its reference; sized to the
    reference's worst latency (the estimator's output delay plus its processing and transport).
    max_queue: how many measurements may wait at once."""

    max_wait_s: float = 1.0
    max_queue: int = 32
    ordered: bool = True  # False: an item older than one released is released at once (a viewer), not rejected

    def __post_init__(self) -> None:
        if not self.max_wait_s >= 0 or self.max_queue < 1:
            raise AlignError(f"align: max_wait_s must be >= 0 and max_queue >= 1, got {self.max_wait_s}, "
                             f"{self.max_queue}")


class Rejected(NamedTuple, Generic[T]):
    stamp: int
    item: T
    reason: str  # one of REASONS


@dataclass
class Batch(Generic[T]):
    """What one call released (in stamp order) and rejected."""

    ready: list[tuple[int, T]] = field(default_factory=list)
    rejected: list[Rejected[T]] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.ready or self.rejected)

    def apply(self, process: Callable[[T], Iterable[Out]], reject: Callable[[str, str], None],
              what: str = "no reference at its stamp") -> list[Out]:
        """The outputs of process() for each released item, in stamp order; reject(reason, detail) for each
        rejected one (a core passes its `ServiceCore.reject`)."""
        for r in self.rejected:
            reject(r.reason, f"stamp {r.stamp}: {what}")
        return [o for _, item in self.ready for o in process(item)]


class StampAligner(Generic[T]):
    """Measurements wait in stamp order until the reference covers them (module doc)."""

    def __init__(self, params: AlignParams | None = None) -> None:
        self.params = params or AlignParams()
        self._max_wait_ns = int(self.params.max_wait_s * NS_PER_S)
        self._stamps: list[int] = []
        self._items: list[T] = []
        self.reference: int | None = None  # newest reference stamp seen
        self.released_until: int | None = None  # stamp of the newest released item
        self.newest: int | None = None  # newest measurement stamp offered (the expiry clock)
        self.released = 0
        self.waited = 0  # released items that had to wait for the reference

    def __len__(self) -> int:
        return len(self._stamps)

    def offer(self, stamp: int, item: T) -> Batch[T]:
        out: Batch[T] = Batch()
        stamp = int(stamp)
        if self.released_until is not None and stamp < self.released_until:
            if self.params.ordered:
                out.rejected.append(Rejected(stamp, item, "out_of_order"))
            else:  # covered: the reference is at least at released_until
                out.ready.append((stamp, item))
                self.released += 1
            return out
        i = bisect.bisect_right(self._stamps, stamp)  # after equal stamps: ties keep their arrival order
        self._stamps.insert(i, stamp)
        self._items.insert(i, item)
        self.newest = stamp if self.newest is None else max(self.newest, stamp)
        self._drain(out, waited=False)
        self._expire(out)
        while len(self._stamps) > self.params.max_queue:
            s, it = self._pop()
            out.rejected.append(Rejected(s, it, "queue_full"))
        return out

    def advance(self, ref_stamp: int) -> Batch[T]:
        """The reference stream has reached ref_stamp (an older stamp changes nothing)."""
        if self.reference is None or ref_stamp > self.reference:
            self.reference = int(ref_stamp)
        out: Batch[T] = Batch()
        self._drain(out, waited=True)
        return out

    def flush(self) -> Batch[T]:
        out: Batch[T] = Batch()
        self._drain(out, waited=True)
        while self._stamps:
            s, it = self._pop()
            out.rejected.append(Rejected(s, it, "end_of_input"))
        return out

    # --- internals ------------------------------------------------------------------------------------------
    def _pop(self) -> tuple[int, T]:
        return self._stamps.pop(0), self._items.pop(0)

    def _release(self, stamp: int, item: T, out: Batch[T], waited: bool) -> None:
        out.ready.append((stamp, item))
        self.released_until = stamp
        self.released += 1
        self.waited += waited

    def _drain(self, out: Batch[T], waited: bool) -> None:
        while self._stamps and self.reference is not None and self._stamps[0] <= self.reference:
            s, it = self._pop()
            self._release(s, it, out, waited)

    def _expire(self, out: Batch[T]) -> None:
        assert self.newest is not None
        while self._stamps and self._stamps[0] < self.newest - self._max_wait_ns:
            s, it = self._pop()
            out.rejected.append(Rejected(s, it, "wait_expired"))
