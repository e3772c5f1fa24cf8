"""The client side of the Foxglove WebSocket protocol, as the live tests use it."""

from __future__ import annotations

import json
import struct
import time

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # the SDK's and the original protocol's
MESSAGE_DATA = 0x01


class Client:
    """The client side of the protocol: every advertised channel kept (advertisements come whenever a topic's
    first message does), message data per subscription."""

    def __init__(self, ws) -> None:
        self.ws, self.channels, self._subs = ws, {}, {}

    def _next(self, deadline: float):
        try:
            msg = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        except TimeoutError:
            return None
        if isinstance(msg, str):
            body = json.loads(msg)
            if body.get("op") == "advertise":
                self.channels.update({ch["topic"]: ch for ch in body["channels"]})
        return msg

    def channel(self, topic: str, deadline: float) -> dict:
        while topic not in self.channels and time.monotonic() < deadline:
            self._next(deadline)
        assert topic in self.channels, f"no advertise of {topic} before the deadline"
        return self.channels[topic]

    def subscribe(self, sub_id: int, ch: dict) -> None:
        self._subs[sub_id] = ch["id"]
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": ch["id"]}]}))

    def data(self, sub_id: int, deadline: float) -> tuple[int, bytes]:
        """The first message data of the subscription. Asked again each second without one: a subscription sent
        right after the advertisement can reach the SDK's server before it registered the channel, which then
        answers "unknown channel" and drops it (seen once in seven runs)."""
        again = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            if time.monotonic() > again:
                self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [sub_id]}))
                self.ws.send(json.dumps({"op": "subscribe",
                                         "subscriptions": [{"id": sub_id, "channelId": self._subs[sub_id]}]}))
                again = time.monotonic() + 1.0
            msg = self._next(min(deadline, again))
            if isinstance(msg, bytes) and msg[0] == MESSAGE_DATA:
                sid, log_time = struct.unpack_from("<IQ", msg, 1)
                if sid == sub_id:
                    return log_time, msg[13:]
        raise AssertionError("no message data before the deadline")

    def messages(self, sub_id: int, until: float, out: list[tuple[int, int]]) -> None:
        """(arrival: time.time_ns(), log_time) of every message data of the subscription until `until`."""
        while time.monotonic() < until:
            msg = self._next(until)
            if isinstance(msg, bytes) and msg[0] == MESSAGE_DATA:
                sid, log_time = struct.unpack_from("<IQ", msg, 1)
                if sid == sub_id:
                    out.append((time.time_ns(), log_time))
