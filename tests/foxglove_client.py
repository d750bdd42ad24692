"""A Foxglove WebSocket client for the tests and the fleet benchmark: it speaks the protocol the
app speaks (serverInfo, advertise, subscribe, binary message frames), subscribes to every
channel advertised (at connection and after), and decodes protobuf messages with the schemas the server sent."""
from __future__ import annotations

import base64
import json
import struct
import threading
import time
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import ClientConnection, connect

# foxglove-sdk 0.30's server accepts foxglove.sdk.v1 (the successor of foxglove.websocket.v1, same messages)
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


def proto_class(name: str, file_descriptor_set: bytes) -> type:
    """The protobuf message class `name` built from a channel's schema (a FileDescriptorSet)."""
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def connect_retrying(url: str, timeout: float, max_queue: int | None = None) -> ClientConnection:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return connect(url, subprotocols=SUBPROTOCOLS, compression=None, proxy=None, max_queue=max_queue, legacy=True,
                           open_timeout=5)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


class Client:
    """Connects, subscribes to everything, and collects (topic, log time ns, decoded message) in a thread."""

    def __init__(self, url: str, timeout: float = 60.0, max_queue: int | None = None):
        self.ws = connect_retrying(url, timeout, max_queue)
        self.server_info = json.loads(self.ws.recv(timeout=10))
        advertise = json.loads(self.ws.recv(timeout=10))
        assert self.server_info["op"] == "serverInfo" and advertise["op"] == "advertise", (self.server_info, advertise)
        self.channels: dict[int, dict[str, Any]] = {}
        self.decoders: dict[int, Any] = {}
        self._subscribe(advertise["channels"])
        self.received: list[tuple[str, int, Any]] = []
        self.frames = 0

    def _subscribe(self, channels: list[dict[str, Any]]) -> None:
        """Subscribe to channels as they are advertised (at connection, or later: a channel made mid-run)."""
        for c in channels:
            self.channels[c["id"]], self.decoders[c["id"]] = c, self._decoder(c)
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": c["id"], "channelId": c["id"]} for c in channels]}))  # subscription id = channel id

    @staticmethod
    def _decoder(c: dict[str, Any]):
        if c["encoding"] == "protobuf":
            cls = proto_class(c["schemaName"], base64.b64decode(c["schema"]))
            return cls.FromString
        return lambda data: json.loads(data)

    def read(self, decode: bool = True) -> threading.Thread:
        """Read frames until the server closes the connection (decode=False only counts them)."""
        def loop() -> None:
            try:
                for frame in self.ws:
                    if isinstance(frame, str) and json.loads(frame).get("op") == "advertise":
                        self._subscribe(json.loads(frame)["channels"])
                    elif isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                        sub, log_time = struct.unpack_from("<IQ", frame, 1)
                        self.frames += 1
                        if decode:
                            self.received.append((self.channels[sub]["topic"], log_time,
                                                  self.decoders[sub](frame[13:])))
            except Exception:  # noqa: BLE001 - the server going away ends the read
                pass
        t = threading.Thread(target=loop, daemon=True)
        t.start()
        return t

    def topic(self, name: str) -> list[Any]:
        return [m for t, _, m in self.received if t == name]

    def close(self) -> None:
        self.ws.close()
