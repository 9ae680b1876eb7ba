"""Crazyflie uSD-card event logs (crazyflie-firmware's uSD deck, event-based logging).

Format (the firmware's format description): byte ``0xBC``, ``uint16`` version,
``uint16`` number of event types; per type ``uint16`` id, a NUL-terminated name, ``uint16``
field count and NUL-terminated field specs ``name(c)``, ``c`` a ``struct`` code; then
records of ``uint16`` type id, the timestamp (the Crazyflie's clock; version 2: ``uint64``
us, version 1: ``uint32`` ms) and the packed little-endian fields of that type; the last 4
bytes are a CRC-32 of everything before them. Both versions read to ``t_us``.

:func:`read_usd_log` reads a whole file at once: one pass over the record headers finds
each record's type and offset (records have a fixed size per type), then each type's
records are decoded together as a NumPy structured array. A file whose CRC does not match,
or whose last record is cut, still gives every record before the damage, with
:attr:`UsdLog.truncated_at` / :attr:`UsdLog.crc_ok` saying so; a file that is no such log
raises :class:`~lumenpose.sensors.errors.InputError` naming the offset.
:func:`write_usd_log` writes one (the tests' logs, a simulated flight as a Crazyflie log).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

MAGIC = 0xBC
VERSIONS = (1, 2)
_STAMP = {1: ("t_ms", "<u4"), 2: ("t_us", "<u8")}  # each version's timestamp


@dataclass
class UsdLog:
    """Each event type's records: ``events[name]`` a structured array with ``t_us`` (the
    Crazyflie clock) and one column per field (named as logged, e.g. ``gyro.x``)."""

    path: str
    version: int
    events: dict[str, np.ndarray] = field(default_factory=dict)
    crc_ok: bool = True
    truncated_at: int | None = None  # byte offset of the first record not read whole

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.events[name]
        except KeyError:
            raise InputError(
                f"{self.path}: no {name!r} events (it has {', '.join(self.events)})"
            ) from None


def _cstr(data: bytes, off: int, path: str) -> tuple[str, int]:
    end = data.find(b"\0", off)
    if end < 0:
        raise InputError(f"{path}: header cut at byte {off} (a name without its NUL)")
    return data[off:end].decode("ascii", "replace"), end + 1


def _u16(data: bytes, off: int, path: str) -> int:
    if off + 2 > len(data):
        raise InputError(f"{path}: header cut at byte {off}")
    return struct.unpack_from("<H", data, off)[0]


def _parse_header(data: bytes, path: str) -> tuple[int, dict[int, tuple[str, np.dtype]], int]:
    if len(data) < 5 or data[0] != MAGIC:
        raise InputError(f"{path}: not a Crazyflie uSD log (byte 0 is not 0xBC)")
    version, n_types = struct.unpack_from("<HH", data, 1)
    if version not in VERSIONS:
        raise InputError(f"{path}: uSD log format version {version} at byte 1 (read: 1, 2)")
    off, types = 5, {}
    for _ in range(n_types):
        tid = _u16(data, off, path)
        name, off = _cstr(data, off + 2, path)
        n_fields = _u16(data, off, path)
        off += 2
        cols: list[tuple[str, object]] = [("id", "<u2"), _STAMP[version]]
        for _ in range(n_fields):
            spec, at = _cstr(data, off, path)
            if not (spec.endswith(")") and "(" in spec):
                raise InputError(f"{path}: field spec {spec!r} at byte {off} is not name(c)")
            fname, code = spec[:-1].split("(", 1)
            try:
                dt = np.dtype("<" + code)
            except TypeError:
                raise InputError(f"{path}: field {fname!r} at byte {off}: code {code!r}") from None
            cols.append((fname, dt))
            off = at
        types[tid] = (name, np.dtype(cols))
    return version, types, off


def read_usd_log(path: str | Path) -> UsdLog:
    """Every record of a uSD event log (module docstring)."""
    path = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: {exc.strerror}") from None
    version, types, off = _parse_header(data, path)
    crc_ok = len(data) >= off + 4 and zlib.crc32(data[:-4]) == struct.unpack("<I", data[-4:])[0]
    end = len(data) - 4 if crc_ok else len(data)
    sizes = {tid: dt.itemsize for tid, (_, dt) in types.items()}
    offsets: dict[int, list[int]] = {tid: [] for tid in types}
    truncated_at = None
    while off < end:  # one pass over the headers: each record's type fixes its size
        if off + 2 > end:
            truncated_at = off
            break
        tid = data[off] | (data[off + 1] << 8)
        size = sizes.get(tid)
        if size is None:
            if crc_ok:
                raise InputError(f"{path}: unknown event type {tid} at byte {off}")
            truncated_at = off  # damaged: keep what came before
            break
        if off + size > end:
            truncated_at = off
            break
        offsets[tid].append(off)
        off += size
    buf = np.frombuffer(data, np.uint8)
    log = UsdLog(path, version, crc_ok=crc_ok, truncated_at=truncated_at)
    for tid, (name, dt) in types.items():
        o = np.asarray(offsets[tid], dtype=np.int64)
        rows = buf[o[:, None] + np.arange(dt.itemsize)] if len(o) else np.empty((0, dt.itemsize))
        events = np.ascontiguousarray(rows, dtype=np.uint8).view(dt).reshape(-1)
        if version == 1:  # ms stamps as us, as version 2 has them
            us = np.dtype([("id", "<u2"), ("t_us", "<u8"), *dt.descr[2:]])
            out = np.empty(len(events), us)
            for f in dt.names or ():
                out["t_us" if f == "t_ms" else f] = events[f]
            out["t_us"] *= 1000
            events = out
        log.events[name] = events
    return log


def write_usd_log(path: str | Path, events: dict[str, dict], version: int = 2) -> None:
    """A uSD event log of ``events``: name to columns (``t_us`` and each field, equal
    lengths; a field's ``struct`` code is its array's dtype), its records in time order,
    the CRC at the end (module docstring)."""
    if version not in VERSIONS:
        raise ValueError(f"version must be one of {VERSIONS}, got {version}")
    head = struct.pack("<BHH", MAGIC, version, len(events))
    stamp = np.dtype(_STAMP[version][1])
    merged = []
    for tid, (name, cols) in enumerate(events.items(), start=1):
        fields = {k: np.asarray(v) for k, v in cols.items() if k != "t_us"}
        head += struct.pack("<H", tid) + name.encode() + b"\0" + struct.pack("<H", len(fields))
        head += b"".join(f"{k}({v.dtype.char})".encode() + b"\0" for k, v in fields.items())
        t_us = np.asarray(cols["t_us"], np.uint64)
        dt = np.dtype(
            [("id", "<u2"), ("t", stamp)]
            + [(k, v.dtype.newbyteorder("<")) for k, v in fields.items()]
        )
        rec = np.empty(len(t_us), dt)
        rec["id"], rec["t"] = tid, t_us if version == 2 else t_us // 1000
        for k, v in fields.items():
            rec[k] = v
        merged += [
            (int(t), tid, k, r.tobytes()) for k, (t, r) in enumerate(zip(t_us, rec, strict=True))
        ]
    merged.sort()
    data = head + b"".join(m[3] for m in merged)
    Path(path).write_bytes(data + struct.pack("<I", zlib.crc32(data)))
