"""``hil run --live``: the session's topics served on Foxglove's WebSocket protocol.

The logger process (``hil/log/writer.py``) runs the server of ``foxglove-sdk`` next to the MCAP
writer and hands it every message it writes, so a user watches the arm, the error and the ILC
input in Foxglove while the session runs (connect to ``ws://HOST:PORT``). The control cycle
does not take part: it fills the ring as always, and a slow or absent client costs it nothing.
The SDK sends a message only to clients that subscribed to its channel.
"""

from __future__ import annotations

from collections.abc import Iterable

#: (topic, schema name, schema encoding, schema text, message encoding) of every topic.
ChannelSpec = tuple[str, str, str, str, str]


class LiveView:
    """A Foxglove WebSocket server with one channel per logged topic."""

    def __init__(self, host: str, port: int, channels: Iterable[ChannelSpec]) -> None:
        import foxglove

        self._server = foxglove.start_server(name="hil-bridge", host=host, port=port)
        self._channels = {
            topic: foxglove.Channel(topic, schema=foxglove.Schema(
                name=name, encoding=schema_encoding, data=schema.encode()),
                message_encoding=message_encoding)
            for topic, name, schema_encoding, schema, message_encoding in channels}

    @property
    def port(self) -> int:
        return int(self._server.port)

    def log(self, topic: str, data: bytes, time_ns: int) -> None:
        self._channels[topic].log(data, log_time=time_ns)

    def stop(self) -> None:
        self._server.stop()
