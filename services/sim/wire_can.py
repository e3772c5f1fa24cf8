"""The simulator's CAN output: measurements (SI) -> the car's frames, bytes exact, and live sending via the hub.

`CanWire` encodes with the gateway's `StreamEncoder` over the same DBCs and mapping the car config gives the
gateway (so another car's DBC changes both sides), with rolling counters and CRCs. Time frames follow
`services.gateway.clocksync`: one GNSS_PPS frame at every whole GPS second (the PPS edge), then GNSS_Time
100-900 ms later carrying that edge's week / time of week and GNSS_PPS_Ref = the pulse's counter.
Correvit_Info goes out with every Correvit_Motion (same cadence): travelled distance, state, quality.

Frames are queued by their bus time (`WireFrame.t_ns`, sim ns); `due(t_ns)` pops those due, in time order.
Values outside a signal's DBC range are saturated like a real sensor's output (e.g. negative wheel speed
noise at standstill -> 0 rpm). Live: `connect(port)` opens one fsdloop `LoopbackBus` per bus (channel from
[interfaces.can.<bus>]) and `send(bus, id, data)` writes a frame.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from services.common.timebase import NS_PER_S, week_tow
from services.gateway.commands import StreamEncoder
from services.gateway.core import GatewaySettings
from services.gateway.dbc_map import StreamMap, load_dbcs

SENSOR_STREAMS = ("wheels", "steering", "brakes", "correvit")
STANDSTILL_MPS = 0.1
STATE_OK, STATE_STANDSTILL = 0, 2


@dataclass(frozen=True, slots=True)
class WireFrame:
    t_ns: int  # when the frame is on the bus (sim time, ns)
    bus: str
    arbitration_id: int
    data: bytes


class CanWire:
    def __init__(
        self,
        config: Any | None = None,
        seed: int = 0,
        time_delay_ns: tuple[int, int] = (100_000_000, 900_000_000),
    ) -> None:
        settings = GatewaySettings.from_config(config) if config is not None else GatewaySettings()
        self.encoder = StreamEncoder(load_dbcs(settings.dbc_paths), settings.mapping)
        self._kind = {name: e.get("kind", name) for name, e in settings.mapping.items()}
        self._by_kind = {kind: name for name, kind in self._kind.items()}
        self._config = config
        self._rng = np.random.default_rng(seed)
        self._delay = time_delay_ns
        self._queue: list[tuple[int, int, WireFrame]] = []
        self._n = 0
        self._distance_m = 0.0
        self._last_correvit_ns: int | None = None
        self._buses: dict[str, can.BusABC] = {}

    # --- encoding -------------------------------------------------------------------------------------------
    def _push(self, t_ns: int, bus: str, ident: int, data: bytes) -> WireFrame:
        f = WireFrame(int(t_ns), bus, ident, data)
        heapq.heappush(self._queue, (f.t_ns, self._n, f))
        self._n += 1
        return f

    def _stream(self, kind: str) -> StreamMap | None:
        name = self._by_kind.get(kind)
        return self.encoder.streams.get(name) if name else None

    def _encode(self, kind: str, t_ns: int, fields: Mapping[str, Any]) -> WireFrame | None:
        sm = self._stream(kind)
        if sm is None:
            return None
        bus, ident, data = self.encoder.encode_stream(sm.stream, saturate(sm, fields))
        return self._push(t_ns, bus, ident, data)

    def measurement(self, kind: str, t_ns: int, values: Mapping[str, Any]) -> bool:
        """Queue the frame(s) of one simulator measurement; False for a kind that is not on CAN."""
        if kind not in SENSOR_STREAMS or self._stream(kind) is None:
            return False
        fields = {k: (list(map(float, v)) if isinstance(v, list | tuple | np.ndarray) else float(v))
                  for k, v in values.items()}
        self._encode(kind, t_ns, fields)
        if kind == "correvit":
            self._correvit_info(t_ns, fields)
        return True

    def _correvit_info(self, t_ns: int, fields: Mapping[str, float]) -> None:
        speed = abs(fields.get("speed", math.hypot(fields["vx"], fields["vy"])))
        if self._last_correvit_ns is not None:
            self._distance_m += speed * (t_ns - self._last_correvit_ns) / NS_PER_S
        self._last_correvit_ns = t_ns
        state = STATE_STANDSTILL if speed < STANDSTILL_MPS else STATE_OK
        self._encode("correvit_info", t_ns, {"distance": self._distance_m, "state": state, "quality": 1.0})

    def pps(self, edge_t_ns: int, label_gps_ns: int, valid: bool = True) -> None:
        """A PPS edge at sim time `edge_t_ns` that is the whole GPS second `label_gps_ns`: queue GNSS_PPS at
        the edge and GNSS_Time (labelling it) 100-900 ms later."""
        if label_gps_ns % NS_PER_S:
            raise ValueError(f"a PPS edge is a whole GPS second, got {label_gps_ns}")
        pulse = self._encode("pps", edge_t_ns, {})
        sm_pps, sm_time = self._stream("pps"), self._stream("gnss_time")
        if sm_time is None:
            return
        week, tow = week_tow(label_gps_ns)
        fields = {"week": week, "tow_ns": tow, "valid": int(valid)}
        if pulse is not None and sm_pps is not None and sm_pps.protection.counter is not None:
            counter = sm_pps.message.decode(pulse.data, decode_choices=False)[sm_pps.protection.counter.name]
            fields["pps_ref"] = int(counter)
        delay = int(self._rng.integers(self._delay[0], self._delay[1] + 1))
        self._encode("gnss_time", edge_t_ns + delay, fields)

    def due(self, t_ns: int) -> list[WireFrame]:
        """Frames on the bus at or before t_ns, in time order (ties: queue order)."""
        out = []
        while self._queue and self._queue[0][0] <= t_ns:
            out.append(heapq.heappop(self._queue)[2])
        return out

    def drain(self) -> list[WireFrame]:
        return self.due(2**63 - 1)

    # --- live -----------------------------------------------------------------------------------------------
    def connect(self, port: int, host: str = "127.0.0.1") -> None:
        """One fsdloop bus per configured bus, channel names from the car config (default: the bus names)."""
        buses = self._config.section("interfaces.can") if self._config is not None else {}
        for bus in {sm.bus for sm in self.encoder.streams.values()}:
            channel = buses.get(bus, {}).get("channel", bus)
            self._buses[bus] = can.Bus(interface="fsdloop", channel=channel, host=host, port=port)

    def send(self, bus: str, arbitration_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=arbitration_id, is_extended_id=arbitration_id > 0x7FF, data=data)
        self._buses[bus].send(msg)

    def send_due(self, t_ns: int) -> int:
        frames = self.due(t_ns)
        for f in frames:
            self.send(f.bus, f.arbitration_id, f.data)
        return len(frames)

    def close(self) -> None:
        for b in self._buses.values():
            b.shutdown()
        self._buses.clear()


def saturate(sm: StreamMap, fields: Mapping[str, Any]) -> dict[str, Any]:
    """Clip each mapped field into its signal's DBC range (in SI), as the sensor's own output would."""
    out = dict(fields)
    group = sm.kind.group
    flat = dict(zip(group[1], out.pop(group[0]), strict=True)) if group and group[0] in out else {}
    for rs in sm.roles:
        src = flat if rs.role in flat else out
        if rs.role not in src:
            continue
        sig = sm.message.get_signal_by_name(rs.signal)
        v = src[rs.role]
        lo = -math.inf if sig.minimum is None else sig.minimum * rs.factor
        hi = math.inf if sig.maximum is None else sig.maximum * rs.factor
        src[rs.role] = type(v)(min(max(v, lo), hi)) if not rs.integer else int(min(max(v, lo), hi))
    if flat:
        out[group[0]] = [flat[r] for r in group[1]]
    return out
