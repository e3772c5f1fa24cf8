"""Offline driver of a core: a recording in stamp order in, the core's outputs out. No Zenoh, no clock.

Inputs are ordered by (stamp, position in the file), so the same recording always gives the same order;
outputs get per-key seq numbers from a fresh SeqStamper and log_time = the input's log_time, so that the
output file is byte-identical between runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator, Sequence

from schemas import SchemaError, decode, encode
from services.common.record import Record
from services.runtime.core import Output, SeqStamper, ServiceCore


def ordered_inputs(core: ServiceCore, records: Iterable[Record]) -> list[Record]:
    wanted = [r for r in records if core.handler_for(r.key) is not None]
    return sorted(wanted, key=lambda r: r.stamp)  # sort is stable: ties keep file order


def drive(
    core: ServiceCore,
    records: Iterable[Record],
    on_output: Callable[[str, object], None] | None = None,
    on_handled: Callable[[Sequence[Output], float, float], None] | None = None,
) -> Iterator[Record]:
    """Feed the core; yield its outputs as Records (payload encoded). A core's exception is counted as the live
    node counts it (`ServiceCore.handle_safely`). `on_handled(outputs, wall_s, cpu_s)` sees each handle's
    outputs, its duration and its CPU time (this thread's; the pipeline's update times). A core with
    `tick_period_ns` (the control) is ticked as its node ticks it, every period from the first input's stamp,
    each tick before the inputs stamped after it."""
    seq = SeqStamper()

    def emit(outputs: Iterable[Output], log_time: int) -> Iterator[Record]:
        for key, msg in outputs:
            seq.stamp(key, msg)
            if on_output:
                on_output(key, msg)
            yield Record(key, encode(msg, key), msg.header.stamp, log_time, msg.header.seq)

    last_log = 0
    period, next_tick = core.tick_period_ns, None
    for rec in ordered_inputs(core, records):
        if period > 0:
            next_tick = rec.stamp if next_tick is None else next_tick
            while next_tick <= rec.stamp:
                yield from emit(core.tick_safely(next_tick), next_tick)
                next_tick += period
        try:
            msg = decode(rec.key, rec.payload)
        except SchemaError as e:
            core.counts["undecodable"] += 1
            core.last_error = str(e)
            continue
        core.counts["received"] += 1
        last_log = rec.log_time
        if on_handled is None:
            outputs = core.handle_safely(rec.key, msg)
        else:
            t0, c0 = time.perf_counter(), time.thread_time()
            outputs = core.handle_safely(rec.key, msg)
            on_handled(outputs, time.perf_counter() - t0, time.thread_time() - c0)
        yield from emit(outputs, rec.log_time)
    yield from emit(core.close(), last_log)
