"""``hil run --live``: the logger serves the session's topics on Foxglove's WebSocket protocol.

The client here is a minimal WebSocket client on a plain socket (RFC 6455 framing, the Foxglove
protocol's JSON ops and binary message-data frames): it sees the channels advertised with their
schemas, subscribes to ``/hil/cycle`` and decodes the records it is sent. Loopback only.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.log.logger import SessionLog
from hil.log.records import CDR_HEADER, CYCLE

pytest.importorskip("foxglove")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Client:
    def __init__(self, port: int) -> None:
        deadline = time.monotonic() + 20
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           "Sec-WebSocket-Version: 13\r\n"
                           "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n"
                           "\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        self.status = head.split(b"\r\n", 1)[0].decode()
        self.buffer = b""

    def _read(self, n: int) -> bytes:
        while len(self.buffer) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the server closed the connection")
            self.buffer += chunk
        out, self.buffer = self.buffer[:n], self.buffer[n:]
        return out

    def frame(self) -> tuple[int, bytes]:
        b0, b1 = self._read(2)
        length = b1 & 0x7F
        if length == 126:
            length = struct.unpack(">H", self._read(2))[0]
        elif length == 127:
            length = struct.unpack(">Q", self._read(8))[0]
        return b0 & 0x0F, self._read(length)

    def send_json(self, obj: dict[str, Any]) -> None:
        data = json.dumps(obj).encode()
        mask = os.urandom(4)
        head = bytes([0x81]) + (bytes([0x80 | len(data)]) if len(data) < 126
                                else bytes([0x80 | 126]) + struct.pack(">H", len(data)))
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def close(self) -> None:
        self.sock.close()


def test_the_live_view_advertises_every_topic_and_streams_cycles(tmp_path: Path) -> None:
    port = _free_port()
    log = SessionLog(tmp_path / "live.mcap", live=("127.0.0.1", port))
    client = _Client(port)
    try:
        assert " 101 " in client.status
        channels: dict[str, dict[str, Any]] = {}
        deadline = time.monotonic() + 20
        while "/hil/cycle" not in channels and time.monotonic() < deadline:
            op, data = client.frame()
            if op == 1:  # text: JSON ops
                msg = json.loads(data)
                if msg.get("op") == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
        assert {"/hil/cycle", "/sim/tcp_truth", "/hil/trial", "/tracker/raw", "/hil/events",
                "/drives/status", "/viz/reference"} <= set(channels)
        cycle = channels["/hil/cycle"]
        assert (cycle["encoding"], cycle["schemaName"]) == ("cdr", "hil/msg/Cycle")
        assert "float64[6] q_r" in cycle["schema"]
        client.send_json({"op": "subscribe",
                          "subscriptions": [{"id": 7, "channelId": cycle["id"]}]})
        time.sleep(0.3)  # the subscription is in before the records are made
        for k in range(200):
            slot = log.claim()
            assert slot is not None
            slot["cycle"]["cycle"], slot["cycle"]["t"] = k, k * 1e-3
            slot["cycle"]["q"] = k
            log.commit()
        got: list[int] = []
        while len(got) < 200 and time.monotonic() < deadline + 20:
            op, data = client.frame()
            if op == 2 and data[0] == 0x01:  # binary message data
                sub, log_time = struct.unpack_from("<IQ", data, 1)
                payload = data[13:]
                assert sub == 7 and payload[:4] == CDR_HEADER
                rec = np.frombuffer(payload[4:], CYCLE.dtype)[0]
                assert log_time == round(float(rec["t"]) * 1e9)
                assert rec["q"][0] == rec["cycle"]
                got.append(int(rec["cycle"]))
        assert got == list(range(200))
    finally:
        client.close()
        summary = log.close()
    assert summary.error is None and summary.messages["/hil/cycle"] == 200


def test_the_shipped_foxglove_layout_is_current_and_names_real_fields() -> None:
    """hil/log/layouts/session.json is what hil/log/layout.py builds, and every message path
    in it names a topic the log has and a field of that topic's message."""
    import re

    from hil.log import layout
    from hil.log.records import CYCLE as cycle_type
    from hil.log.writer import channel_specs

    assert layout.SHIPPED.read_text() == layout.build() + "\n", "run python -m hil.log.layout"
    specs = {topic: (name, schema) for topic, name, _, schema, _ in channel_specs()}
    text = layout.SHIPPED.read_text()
    for path in layout.message_paths():
        assert json.dumps(path)[1:-1] in text
        topic, field = re.fullmatch(r"(/[a-z_/]+)(?:\{[^}]*\})?\.([a-z_]+)(?:\[\d\])?",
                                    path).groups()
        assert topic in specs, path
        name, schema = specs[topic]
        if name == cycle_type.name:
            assert field in cycle_type.dtype.names, path
        else:
            assert f'"{field}"' in schema, path
    for topic in ("/viz/reference", "/viz/measured", "/viz/truth", "/hil/events"):
        assert f'"{topic}"' in text and topic in specs
