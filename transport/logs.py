"""MCAP logs: writing every payload with its schema, reading (even truncated files), smoothing.

Chunks of 128 KiB, flushed about once a second, so a recorder killed with SIGKILL leaves a
file readable up to its last complete chunk (docs/design.md: mcap 1.6 keeps the open chunk in
memory). Reading uses the stream reader (no footer needed) and stops at the first damage.
"""

from __future__ import annotations

import json
import os
import struct
import time
from pathlib import Path

from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from lumenpose.sensors.errors import LumenposeError

from . import codec
from .log_channels import StandardChannels

ENCODING = "lumenpose-binary"


class McapLogWriter:
    """Every payload on its raw channel (its key, ``lumenpose-binary``), and with
    ``standard`` its standard channels (:mod:`.log_channels`: Foxglove schemas, JSON)."""

    def __init__(
        self, path, chunk_size: int = 128 * 1024, flush_s: float = 1.0, standard: bool = True
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._f, chunk_size=chunk_size)
        self._w.start(profile="", library="lumenpose")
        self._standard = StandardChannels(self._w) if standard else None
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
        if self._standard is not None:
            self._standard.add(key, payload, t_ns)

    def maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self._flush_s:
            self._w.flush()
            self._f.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        if self._standard is not None:
            self._w.add_metadata("lumenpose.clock", self._standard.clock_metadata())
        self._w.finish()
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


MCAP_MAGIC = b"\x89MCAP0\r\n"


class LogError(LumenposeError, ValueError):
    """A file that is not an MCAP log, or a log without what was asked of it."""


class LogContents(list):
    """``(key, payload, log_time_ns)`` of every message read, in log-time order, and what
    was lost: ``bytes_lost`` after the last complete record (0 for a whole file)."""

    def __init__(self, messages, path, bytes_total: int, bytes_lost: int):
        super().__init__(messages)
        self.path, self.bytes_total, self.bytes_lost = str(path), bytes_total, bytes_lost

    @property
    def truncated(self) -> bool:
        return self.bytes_lost > 0

    def prefixes(self) -> list[str]:
        """The key prefixes of the agents in the log: those of its ``<prefix>/<agent>/anchors``
        channels (every publisher sends its anchor map), sorted."""
        return sorted({k.rsplit("/", 2)[0] for k, _, _ in self if k.endswith("/anchors")})

    def summary(self) -> dict:
        return {"messages": len(self), "truncated": self.truncated, "bytes_lost": self.bytes_lost}


class _Counting:
    """A binary file whose ``read`` counts the bytes it has returned."""

    def __init__(self, f):
        self.f, self.count = f, 0

    def read(self, n: int = -1) -> bytes:
        b = self.f.read(n)
        self.count += len(b)
        return b


def _scan(path, out: list) -> tuple[int, int]:
    """Append every record of an MCAP file to ``out`` (``mcap.records``), up to the first
    damaged or missing one; ``(bytes in the file, bytes after the last complete record)``.
    Raises :class:`LogError` naming the file if it is not an MCAP file."""
    with open(path, "rb") as f:
        total = os.fstat(f.fileno()).st_size
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogError(f"{path}: not an MCAP file")
        f.seek(0)
        src = _Counting(f)
        good = 0  # bytes through the last complete record (chunk) read
        try:
            for rec in StreamReader(src).records:  # type: ignore[arg-type]  # has read()
                good = src.count
                out.append(rec)
            good = total
        except (McapError, EOFError, ValueError, OSError, struct.error):
            pass  # truncated (a record's fields cut short: struct.error): keep what was read
    return total, total - good


def read_log(path) -> LogContents:
    """Every raw message (``lumenpose-binary``) of an MCAP log, up to the first damaged or
    missing record (a truncated file gives what was completely written, and says how much
    was lost).

    Raises :class:`LogError` naming the file if it is not an MCAP file, ``OSError`` if it
    cannot be read."""
    records: list = []
    total, lost = _scan(path, records)
    channels: dict[int, str] = {}  # the raw ones: the standard channels derive from them
    out = []
    for rec in records:
        if isinstance(rec, Channel) and rec.message_encoding == ENCODING:
            channels[rec.id] = rec.topic
        elif isinstance(rec, Message) and rec.channel_id in channels:
            out.append((channels[rec.channel_id], bytes(rec.data), rec.log_time))
    out.sort(key=lambda m: m[2])
    return LogContents(out, path, total, lost)


def recover(path, out) -> dict:
    """Write to ``out`` every schema, channel and message of the log ``path`` up to its first
    damaged record, with the index and summary a killed recorder never wrote, so that any
    MCAP reader opens it (``mcap recover`` does the same). Returns what it read."""
    records: list = []
    total, lost = _scan(path, records)
    schemas: dict[int, int] = {0: 0}
    channels: dict[int, int] = {}
    n = 0
    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="lumenpose (recovered)")
        for rec in records:
            if isinstance(rec, Schema):
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.schema_id in schemas:
                channels[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schemas[rec.schema_id], rec.metadata
                )
            elif isinstance(rec, Message) and rec.channel_id in channels:
                w.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                              rec.publish_time, rec.sequence)  # fmt: skip
                n += 1
        w.finish()
    return {"messages": n, "truncated": lost > 0, "bytes_lost": lost, "bytes_total": total}


def log_info(path) -> dict:
    """What a log holds: per channel its topic, encodings, schema, message count, rate and
    time span; the whole log's span and truncation (``lumenpose info``)."""
    records: list = []
    total, lost = _scan(path, records)
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    chans = {r.id: r for r in records if isinstance(r, Channel)}
    seen: dict[int, list] = {}  # channel id -> [count, first, last]
    for r in records:
        if isinstance(r, Message) and r.channel_id in chans:
            c = seen.setdefault(r.channel_id, [0, r.log_time, r.log_time])
            c[0] += 1
            c[1], c[2] = min(c[1], r.log_time), max(c[2], r.log_time)
    rows = []
    for cid, ch in sorted(chans.items(), key=lambda kv: kv[1].topic):
        n, t0, t1 = seen.get(cid, [0, 0, 0])
        sc = schemas.get(ch.schema_id)
        rows.append({
            "topic": ch.topic,
            "message_encoding": ch.message_encoding,
            "schema": sc.name if sc else None,
            "schema_encoding": sc.encoding if sc else None,
            "messages": n,
            "rate_hz": (n - 1) / ((t1 - t0) * 1e-9) if n > 1 and t1 > t0 else None,
        })  # fmt: skip
    spans = [v[1:] for v in seen.values()]
    t0 = min((s[0] for s in spans), default=0)
    t1 = max((s[1] for s in spans), default=0)
    maps = [c.topic for c in chans.values()
            if c.message_encoding == ENCODING and c.topic.endswith("/anchors")]  # fmt: skip
    return {
        "path": str(path),
        "bytes": total,
        "truncated": lost > 0,
        "bytes_lost": lost,
        "messages": sum(v[0] for v in seen.values()),
        "start_ns": t0,
        "end_ns": t1,
        "duration_s": (t1 - t0) * 1e-9,
        "prefixes": sorted({t.rsplit("/", 2)[0] for t in maps}),
        "agents": sorted({t.rsplit("/", 2)[1] for t in maps}),
        "channels": rows,
    }


class DecoderFactory(McapDecoderFactory):
    """Decoders for ``mcap``'s ``iter_decoded_messages``: ``lumenpose-binary`` (the codec's
    records and messages; STATUS and ANCHORS as dicts) and ``json``. With
    ``mcap_protobuf.decoder.DecoderFactory`` beside it, every channel of a log decodes."""

    def decoder_for(self, message_encoding: str, schema):
        if message_encoding == ENCODING:
            return codec.decode
        if message_encoding == "json":
            return lambda data: json.loads(bytes(data))
        return None


def log_prefix(log: LogContents, prefix: str | None) -> str:
    """The prefix to read ``log`` under: ``prefix`` if the log has agents under it, else the
    log's only one. Raises :class:`LogError` naming what the log has otherwise."""
    have = log.prefixes()
    if prefix is None and len(have) == 1:
        return have[0]
    if prefix is not None and prefix in have:
        return prefix
    if not have:
        raise LogError(f"{log.path}: no agent in the log (no <prefix>/<agent>/anchors channel)")
    if prefix is None:
        raise LogError(f"{log.path}: several prefixes, choose one with --prefix: {have}")
    raise LogError(f"{log.path}: no agent under prefix {prefix!r}; the log has {have}")
