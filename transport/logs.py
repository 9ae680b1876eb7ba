"""MCAP logs: writing every payload with its schema, reading (even truncated files), smoothing.

Chunks of 128 KiB, flushed about once a second, so a recorder killed with SIGKILL leaves a
file readable up to its last complete chunk (DESIGN.md: mcap 1.6 keeps the open chunk in
memory). Reading uses the stream reader (no footer needed) and stops at the first damage.
"""

from __future__ import annotations

import time
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from . import codec

ENCODING = "lumenpose-binary"


class McapLogWriter:
    def __init__(self, path, chunk_size: int = 128 * 1024, flush_s: float = 1.0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._f, chunk_size=chunk_size)
        self._w.start(profile="", library="lumenpose")
        self._schemas: dict[int, int] = {}
        self._channels: dict[str, int] = {}
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self.count = 0

    def _channel(self, key: str, payload: bytes) -> int:
        if key in self._channels:
            return self._channels[key]
        try:
            t = codec.peek_type(payload)
        except codec.DecodeError:
            t = 0
        if t not in self._schemas:
            name = codec.encoding_schema(t) if t else "lumenpose/unknown"
            self._schemas[t] = self._w.register_schema(
                name=name, encoding=ENCODING, data=(codec.__doc__ or "").encode()
            )
        self._channels[key] = self._w.register_channel(
            topic=key, message_encoding=ENCODING, schema_id=self._schemas[t]
        )
        return self._channels[key]

    def write(self, key: str, payload: bytes, t_ns: int) -> None:
        self._w.add_message(
            self._channel(key, payload), log_time=t_ns, data=payload, publish_time=t_ns
        )
        self.count += 1

    def maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self._flush_s:
            self._w.flush()
            self._f.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        self._w.finish()
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_log(path) -> list[tuple[str, bytes, int]]:
    """``(key, payload, log_time_ns)`` of every message, in file order, up to the first
    damaged or missing record (a truncated file gives what was completely written)."""
    channels: dict[int, str] = {}
    out = []
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    out.append((channels[rec.channel_id], bytes(rec.data), rec.log_time))
                elif isinstance(rec, Schema):
                    continue
        except (McapError, EOFError, ValueError, OSError):
            pass  # truncated: keep what was read
    out.sort(key=lambda m: m[2])
    return out
