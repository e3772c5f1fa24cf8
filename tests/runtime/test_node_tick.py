"""The node's periodic tick (ServiceCore.tick_period_ns): every period of the node's clock, simulated time too,
in the worker thread, published like a handler's outputs; missed periods skipped, not burst."""

from __future__ import annotations

import threading

from schemas import Header, decode, keys
from schemas import messages as m
from services.runtime import zsession
from services.runtime.clock import SimClock
from services.runtime.core import ServiceCore
from services.runtime.node import Node
from tests.conftest import wait_for

PERIOD = 10_000_000
T0 = 1_400_000_000_000_000_000  # a GPS time (ns)


class Ticking(ServiceCore):
    name = "ticking"

    def __init__(self) -> None:
        super().__init__()
        self.tick_period_ns = PERIOD
        self.at: list[int] = []
        self.threads: set[str] = set()

    def tick(self, now_ns: int):
        self.at.append(now_ns)
        self.threads.add(threading.current_thread().name)
        return [(keys.AS_STATUS.key(), m.AutonomousStatus(header=Header(now_ns, 0, ""), state=1, mission="x",
                                                          reason=""))]


def test_ticks_follow_the_simulated_clock_and_are_published(router: str) -> None:
    wall = [0]
    clock = SimClock(period_ns=5_000_000, wall=lambda: wall[0])  # wall time stands still: only updates move it
    session = zsession.open_client(router)
    seen: list[int] = []
    session.declare_subscriber(keys.AS_STATUS.key(),
                               lambda s: seen.append(decode(str(s.key_expr), s.payload.to_bytes()).header.stamp))
    core = Ticking()
    node = Node(core, session, name="ticking", clock=clock)
    node.start()
    try:
        threading.Event().wait(0.05)
        assert core.at == []  # no time yet: no tick
        for i in range(11):  # 50 ms of simulated time in 5 ms clock messages
            clock.update(T0 + i * 5_000_000, wall_ns=i)
            wait_for(lambda i=i: core.at and core.at[-1] >= T0 + (i - i % 2) * 5_000_000, timeout=5,
                     what=f"the tick of clock message {i}", poll=0.001)
        assert core.at == [T0 + k * PERIOD for k in range(6)]
        assert core.threads == {"ticking-core"}  # the worker's thread, as the handlers
        # the clock jumps 35 ms: the tick due at 60 ms comes now (85 ms), those of 70 and 80 ms are skipped
        clock.update(T0 + 85_000_000, wall_ns=20)
        wait_for(lambda: core.at[-1] == T0 + 85_000_000, timeout=5, what="the tick after the jump", poll=0.001)
        threading.Event().wait(0.05)
        assert core.at[6:] == [T0 + 85_000_000]
        assert core.counts["ticks_skipped"] == 2 and core.counts["ticks"] == 7
        wait_for(lambda: len(seen) == 7, timeout=5, what="every tick's output published")
        assert seen == core.at
    finally:
        node.stop()
        session.close()
