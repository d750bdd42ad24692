"""The Foxglove WebSocket server a run is watched through: wire messages in, Foxglove's channels out
(`radio.foxglove_channels`), never blocking on a client. The live viewer process (`radio.viewer`)
feeds it from the radio and `lunarfleet replay FILE --live` from a recording; neither imports the other.
"""
from __future__ import annotations

import threading
import time

import foxglove
from foxglove.websocket import ChannelView, Client

from . import wire
from .cli_types import parse_address
from .foxglove_channels import TOPICS, FoxgloveView, topic
from .session import SessionError

SCENE_HZ = 30.0  # scenes per second served: a screen's pace (the fleet makes ~500 decisions/s)


class LiveServer:
    """A Foxglove WebSocket server fed with wire messages; `feed` is thread-safe and never blocks
    on a client (the SDK queues per client and drops the oldest frames of a slow one)."""

    def __init__(self, host: str, port: int, keys: wire.Keys, backlog: int = 256, scene_hz: float | None = None):
        self.host = host
        self._ctx = foxglove.Context()
        self._view = FoxgloveView(keys, scene_hz)
        self._lock = threading.Lock()
        self._late = threading.Event()
        self.subscribed = threading.Event()
        self._channels = {t.name: foxglove.Channel(t.name, schema=t.schema, message_encoding=t.message_encoding,
                                                   context=self._ctx) for t in TOPICS.values()}
        self.server = foxglove.start_server(name="lunarfleet", host=host, port=port, context=self._ctx,
                                            server_listener=self, message_backlog_size=backlog)
        threading.Thread(target=self._late_joiners, name="late", daemon=True).start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.server.port}"

    def feed(self, key: str, data: bytes) -> None:
        now = time.time_ns()
        with self._lock:
            for name, payload in self._view.feed(key, data, now):
                self._channel(name).log(payload, log_time=now)

    def _channel(self, name: str) -> foxglove.Channel:
        ch = self._channels.get(name)
        if ch is None:  # a rover's belief: its channel comes with its first message
            t = topic(name)
            ch = self._channels[name] = foxglove.Channel(name, schema=t.schema, message_encoding=t.message_encoding,
                                                         context=self._ctx)
        return ch

    # foxglove.websocket.ServerListener
    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self.subscribed.set()
        if channel.topic == "/map":
            self._late.set()

    def _late_joiners(self) -> None:
        """Re-log the running episode's grid and scene for whoever subscribed since: the grid comes once per episode."""
        while True:
            self._late.wait()
            self._late.clear()
            with self._lock:
                if self._view.map is not None:
                    now = time.time_ns()
                    self._channels["/map"].log(self._view.grid(now), log_time=now)
                    self._channels["/scene"].log(self._view.last_scene, log_time=now)

    def close(self) -> None:
        self.server.stop()


def serve(address: str, keys: wire.Keys, backlog: int = 256, scene_hz: float | None = SCENE_HZ) -> LiveServer:
    """A LiveServer on [HOST:]PORT; SessionError if it cannot listen there."""
    host, port = parse_address(address)
    try:
        return LiveServer(host, port, keys, backlog, scene_hz)
    except RuntimeError as e:  # the SDK's bind error
        raise SessionError(f"cannot serve the live view on {host}:{port}: {e}") from None
