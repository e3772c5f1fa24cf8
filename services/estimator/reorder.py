"""The estimator's one reordering mechanism: admission (future, late, duplicate: checked here only) and release
of inputs in measurement-time order, interleaved with the output ticks they complete.

Released, sorted by (stamp, RANK, input name, arrival), once the newest stamp seen is more than `delay` past
them (strictly, so that every message sharing a stamp is released together, whatever order they came in).
With no delay (the live default) the IMU, the process input and two thirds of the messages, does not wait
for the next message: it is released as it arrives (after what is older and the ticks before its stamp),
as nothing sharing its stamp is applied before it (RANK 0); the other inputs wait for a newer stamp, so that
the mapping (the steering and the gyro rate a wheel sample is read with) does not depend on the arrival
order of messages sharing a stamp. A message older than what was released (within the history)
is released at once too, `late_applied`: the filter applies it at its true time (FusionCore rewinds its
history), so it changes the states published after it, never those before.

The horizon also waits for the IMU (`process_wait`: `imu_wait_s`): a tick is not published, nor a
measurement released, past the newest IMU sample while that sample is at most `process_wait` behind the newest
stamp. Live, a wheel-speed frame stamped after an IMU sample can arrive before it (the IMU takes one more hop,
the ins); without the wait, that frame would publish the tick between them from a state predicted without the
IMU sample that the same tick has offline, where inputs come in stamp order (a run's yaw rate RMSE 3x the
offline re-run's; under load the ins's output lags the CAN streams' by up to ~90 ms). With the IMU more than
the wait behind, ticks go on without it (flagged IMU timeout once it is past `timeouts_s.imu`).
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Callable

from services.estimator.ekf_model import RANK
from services.estimator.measurements import KIND
from services.runtime.core import Output
from services.runtime.stats import Counts

Item = tuple  # (stamp, rank, input name, arrival number, values)
Release = Callable[[Item], None]
Publish = Callable[[int, list], None]  # publish(limit, out): every output tick before limit


class _RecentStamps:
    """Stamps seen of one input within the history window: duplicate detection in any arrival order."""

    __slots__ = ("order", "stamps")

    def __init__(self) -> None:
        self.stamps: set[int] = set()
        self.order: deque[int] = deque()


class Reorder:
    """newest: the newest stamp admitted; horizon: every message with a stamp before it has been released."""

    def __init__(self, delay_ns: int, history_ns: int, future_ns: int, counts: Counts,
                 process_wait_ns: int = 0) -> None:
        self._delay, self._history, self._future, self._counts = delay_ns, history_ns, future_ns, counts
        self._wait = process_wait_ns
        self._process_newest: int | None = None  # the newest stamp of the process input (rank 0: the IMU)
        self._oldest: int | None = None  # before the first IMU sample: the oldest stamp admitted
        self._rank = {name: RANK[kind] for name, kind in KIND.items()}
        self._heap: list[Item] = []
        self._n = 0
        self.newest: int | None = None
        self.horizon: int | None = None
        self._seen = {name: _RecentStamps() for name in KIND}

    def check(self, name: str, stamp: int) -> str | None:
        """Why the message cannot be admitted (future, late, duplicate), or None; None remembers its stamp."""
        newest = self.newest
        if newest is not None:
            if stamp > newest + self._future:
                return "future"
            if stamp < newest - self._history:
                return "late"
        seen = self._seen[name]
        stamps = seen.stamps
        if stamp in stamps:
            return "duplicate"
        order, oldest = seen.order, (newest or stamp) - self._history
        while order and order[0] < oldest:
            stamps.discard(order.popleft())
        order.append(stamp)
        stamps.add(stamp)
        return None

    def offer(self, name: str, stamp: int, values: tuple, release: Release, publish: Publish) -> list[Output]:
        """An admitted message: release what it makes due (in order, each after the ticks before it)."""
        self._n += 1
        item = (stamp, self._rank[name], name, self._n, values)
        newest = self.newest
        if newest is None or stamp > newest:
            self.newest = newest = stamp
        process = item[1] == 0
        p = self._process_newest
        if process and (p is None or stamp > p):
            self._process_newest = p = stamp
        horizon = self.horizon
        if horizon is not None and stamp < horizon:
            self._counts["late_applied"] += 1
            release(item)
            return []
        out: list[Output] = []
        heap = self._heap
        eager = not self._delay and process  # the process input: nothing at its stamp goes before it
        if not eager:
            heapq.heappush(heap, item)
        limit = newest - self._delay  # release everything strictly older
        if p is not None:
            if newest - p <= self._wait:  # not past the IMU while it is due (module doc)
                limit = min(limit, stamp if eager else p + 1)
        elif self._wait:  # no IMU sample yet: hold everything for up to the wait (the first may be older)
            oldest = self._oldest = stamp if self._oldest is None else min(self._oldest, stamp)
            if newest - oldest <= self._wait:
                return out
        if horizon is None or limit > horizon:
            while heap and heap[0][0] < limit:
                it = heapq.heappop(heap)
                publish(it[0], out)
                release(it)
            self.horizon = limit
            publish(limit, out)
        if eager:
            release(item)
        return out

    def close(self, release: Release, publish: Publish) -> list[Output]:
        """End of input: release what waits and publish every tick up to the newest stamp."""
        out: list[Output] = []
        heap = self._heap
        while heap:
            it = heapq.heappop(heap)
            publish(it[0], out)
            release(it)
        if self.newest is not None:
            self.horizon = self.newest + 1
            publish(self.newest + 1, out)
        return out
