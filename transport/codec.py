"""Wire format: a versioned, compact binary encoding of every lumenpose record.

Every payload starts with a 4-byte header ``b"LP"``, ``version`` (u8, = 1), ``type`` (u8),
then a fixed little-endian body (sizes in bytes; f8 = float64, f4 = float32)::

    1 IMU      t f8 | gyro 3 f8 (rad/s) | accel 3 f8 (m/s^2)                        56
    2 CCD      t f8 | anchor u4 | sigma_m f8 | n u1 | readings n f8 (m, NaN = none) 21+8n
    3 PSD      t f8 | k u1 | k x (id u4 | x f8 | y f8 | cxx f8 | cxy f8 | cyy f8)   9+44k
    4 POSE     t f8 | p 3 f8 | q_wxyz 4 f8 | v 3 f8 | cov 21 f8 (upper triangle of the
               6x6 pose covariance, [omega, p] order, row-major) | flags u1          257
    5 STATUS   UTF-8 JSON object (once a second; human-readable on purpose)
    6 RAWCCD   t f8 | anchor u4 | unit u1 | n u2 | pixels n u2 (ADC counts)        15+2n
    7 RAWPSD   t0 f8 | fs f8 | n u4 | samples n x 4 f4 (V, anodes X1 X2 Y1 Y2)       20+16n
    8 ANCHORS  UTF-8 JSON: an agent document (transport/anchors.py: {"version": 2, "imu",
               "anchors": [{id,x,y,z,..}], "sensors": [{kind, spec, body_T_sensor, ..}]})
    9 IMUBATCH n u2 | n x IMU body (time-ordered samples)                          2+56n
   10 POSEBATCH n u2 | n x POSE body                                             2+257n
   11 SWEEP    t f8 | station u1 | sigma_rad f8 | k u1 |
               k x (photodiode u1 | sweep u1 | angle f8 (rad))                   18+10k
   12 UWB      t f8 | anchor u4 | range_m f8 | sigma_m f8                           28

Types 2, 3, 11 and 12 are sensor kinds' records: their bodies are written and read by the
kind's own module (``lumenpose.sensors.lccd``, ``.psd``, ``.lighthouse``, ``.uwb``), which
the codec finds in the registry (:mod:`lumenpose.sensors.registry`), as it finds a
plugin's kind under its own id; the codec owns the rest.

Batches carry exactly the single messages' bodies: a publisher may send its IMU in batches
(``--imu-batch N``) to cut the per-message cost on the network and in the node, and the
node then answers with one POSEBATCH per IMU batch (a pose per sample, as always).

The zenoh ``encoding`` is ``application/octet-stream;lumenpose/<type>/v1``. Decoding
validates the magic, version, type, exact length, finite values (NaN only where the format
says so), positive covariances - and raises :class:`DecodeError` naming what is wrong. It
never returns a half-read record.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from math import isfinite

import numpy as np

from lumenpose.sensors import registry
from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.records import ImuSample

MAGIC = b"LP"
#: the wire version every payload is written with; 2: the anchor map is an agent
#: document of version 2 (several sensors: lumenpose.transport.anchors); every other
#: body as in 1
VERSION = 2
#: the versions a payload is read from (docs/design.md: Wire versions)
READABLE = (1, 2)
IMU, CCD, PSD, POSE, STATUS, RAWCCD, RAWPSD, ANCHORS, IMUBATCH, POSEBATCH, SWEEP = range(1, 12)
#: the codec's own message types; a sensor kind's records (CCD 2, PSD 3, SWEEP 11 and
#: any other kind: lumenpose.sensors.registry) are named by :func:`type_name`
CORE_TYPE_NAMES = {
    IMU: "imu",
    POSE: "pose",
    STATUS: "status",
    RAWCCD: "rawccd",
    RAWPSD: "rawpsd",
    ANCHORS: "anchors",
    IMUBATCH: "imubatch",
    POSEBATCH: "posebatch",
}
_HDR = struct.Struct("<2sBB")
_IMU = struct.Struct("<d3d3d")
_POSE = struct.Struct("<d3d4d3d21dB")
_RAWCCD = struct.Struct("<dIBH")
_RAWPSD = struct.Struct("<ddI")
_COUNT = struct.Struct("<H")
_IU = np.triu_indices(6)
_IU_FLAT = np.ravel_multi_index(_IU, (6, 6))  # the upper triangle, row-major


class DecodeError(LumenposeError, ValueError):
    """A payload that is not a valid lumenpose message; the message says why."""


#: POSE ``flags`` bits
SMOOTHED = 1  # the fixed-lag smoother's estimate (``pose/smoothed``)
TRUTH = 2  # ground truth (simulated agents' ``truth``)
DEGRADED = 4  # the position sigma exceeds the node's converged bound (``--converged-mm``)
NEW_TRACK = 8  # within a second of an estimator (re)start: not continuous with the poses before


@dataclass(frozen=True)
class PoseMsg:
    t_s: float
    p_m: np.ndarray  # (3,)
    q_wxyz: np.ndarray  # (4,)
    v_m_s: np.ndarray  # (3,)
    cov: np.ndarray  # (6, 6) [omega, p]
    flags: int = 0  # SMOOTHED | TRUTH | DEGRADED | NEW_TRACK


@dataclass(frozen=True)
class RawCcdLine:
    """One unit's line image of one exposure; ``anchor_id``: the LED flashing in its slot."""

    t_s: float
    anchor_id: int
    unit: int
    pixels: np.ndarray  # uint16


@dataclass(frozen=True)
class ImuBatch:
    """IMU samples in one message, time-ordered. Decoded, it also carries them as one
    ``(N, 7)`` array ``[t, gyro, accel]`` (``table``), so that an estimator takes the batch
    in one call (:meth:`arrays`)."""

    samples: tuple  # ImuSample, time-ordered
    table: np.ndarray | None = field(default=None, compare=False, repr=False)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(t (N,), gyro (N, 3), accel (N, 3))``."""
        a = self.table
        if a is None:
            a = np.array([[s.t_s, *s.gyro_rad_s, *s.accel_m_s2] for s in self.samples])
            a = a.reshape(-1, 7)
        return a[:, 0], a[:, 1:4], a[:, 4:7]


@dataclass(frozen=True)
class PoseBatch:
    poses: tuple  # PoseMsg


def poses_of(msg) -> tuple:
    """The poses a ``pose`` key's message carries: a POSE's one, a POSEBATCH's all (a node
    answers an IMU batch, or the IMU payloads it fused as one after falling behind, with
    one POSEBATCH)."""
    return msg.poses if isinstance(msg, PoseBatch) else (msg,)


class ImuBatcher:
    """Records -> wire messages with IMU samples in IMUBATCHes of up to ``n``. A partial
    batch goes out before any other record, so that no record overtakes an older one on
    the wire, and at :meth:`flush`; ``n = 1`` passes every record through."""

    def __init__(self, n: int = 1):
        self.n = max(1, int(n))
        self._held: list = []

    def add(self, record) -> list:
        if self.n == 1:
            return [record]
        if isinstance(record, ImuSample):
            self._held.append(record)
            return self.flush() if len(self._held) == self.n else []
        return self.flush() + [record]

    def flush(self) -> list:
        out = [ImuBatch(tuple(self._held))] if self._held else []
        self._held = []
        return out


@dataclass(frozen=True)
class RawPsdBlock:
    t0_s: float
    fs_hz: float
    samples_v: np.ndarray  # (n, 4) float32


def type_name(msg_type: int) -> str:
    """``imu``, ``pose``, ..., or a sensor kind's wire name (``ccd``, ``sweep``, ...)."""
    name = CORE_TYPE_NAMES.get(msg_type)
    if name is None:
        kind = registry.of_wire(msg_type)
        if kind is None:
            raise KeyError(msg_type)
        name = kind.wire_name
    return name


def encoding_schema(msg_type: int) -> str:
    return f"lumenpose/{type_name(msg_type)}/v1"


def record_type_id(record_type: type) -> int:
    """The message type of a sensor record type (``KeyError`` for another type)."""
    kind = registry.of_type(record_type)
    if kind is None:
        raise KeyError(record_type)
    return kind.wire_id


def _check_kinds() -> None:
    """No sensor kind takes a core message type."""
    for k in registry.kinds():
        if k.wire_id in CORE_TYPE_NAMES:
            raise registry.InputError(
                f"sensor kind {k.name!r}: wire id {k.wire_id} is the codec's "
                f"{CORE_TYPE_NAMES[k.wire_id]!r} message"
            )


def _hdr(t: int) -> bytes:
    return _HDR.pack(MAGIC, VERSION, t)


_IMU_HDR, _POSE_HDR = _hdr(IMU), _hdr(POSE)


def encode(msg) -> bytes:
    """Bytes of one record/message (see the module docstring for the layout)."""
    if isinstance(msg, ImuSample):
        return _IMU_HDR + _IMU.pack(msg.t_s, *msg.gyro_rad_s.tolist(), *msg.accel_m_s2.tolist())
    if isinstance(msg, PoseMsg):
        return _POSE_HDR + _pose_body(msg)
    if isinstance(msg, ImuBatch):
        n = _batch_size("imubatch", len(msg.samples))
        return b"".join(
            [_hdr(IMUBATCH), _COUNT.pack(n)]
            + [_IMU.pack(s.t_s, *s.gyro_rad_s, *s.accel_m_s2) for s in msg.samples]
        )
    if isinstance(msg, PoseBatch):
        n = _batch_size("posebatch", len(msg.poses))
        return b"".join([_hdr(POSEBATCH), _COUNT.pack(n)] + [_pose_body(p) for p in msg.poses])
    if isinstance(msg, RawCcdLine):
        px = np.asarray(msg.pixels, dtype="<u2")
        return _hdr(RAWCCD) + _RAWCCD.pack(msg.t_s, msg.anchor_id, msg.unit, len(px)) + px.tobytes()
    if isinstance(msg, RawPsdBlock):
        s = np.asarray(msg.samples_v, dtype="<f4").reshape(-1, 4)
        return _hdr(RAWPSD) + _RAWPSD.pack(msg.t0_s, msg.fs_hz, len(s)) + s.tobytes()
    kind = registry.of_record(msg)
    if kind is not None:
        return _hdr(kind.wire_id) + kind.encode(msg)
    raise TypeError(f"cannot encode {type(msg).__name__}")


def _pose_body(msg: PoseMsg) -> bytes:
    """t, p, q_wxyz, v, the upper triangle of the 6x6 covariance (row-major), flags."""
    head = np.concatenate([msg.p_m, msg.q_wxyz, msg.v_m_s, np.asarray(msg.cov).ravel()[_IU_FLAT]])
    return _POSE.pack(msg.t_s, *head.tolist(), msg.flags)


def _batch_size(name: str, n: int) -> int:
    if not 1 <= n <= 65535:
        raise ValueError(f"{name}: 1 to 65535 items, got {n}")
    return n


def _pose(v) -> PoseMsg:
    _finite("pose", *v[:-1])
    cov = np.zeros((6, 6))
    cov[_IU] = v[11:32]
    cov = cov + np.triu(cov, 1).T
    return PoseMsg(v[0], np.array(v[1:4]), np.array(v[4:8]), np.array(v[8:11]), cov, v[32])


def _count(name: str, body, item: int) -> int:
    if len(body) < _COUNT.size:
        raise DecodeError(f"{name}: truncated header")
    (n,) = _COUNT.unpack_from(body)
    if n == 0:
        raise DecodeError(f"{name}: empty batch")
    _size(name, len(body), _COUNT.size + item * n)
    return n


def encode_json(msg_type: int, doc: dict) -> bytes:
    if msg_type not in (STATUS, ANCHORS):
        raise ValueError("only STATUS and ANCHORS are JSON messages")
    return _hdr(msg_type) + json.dumps(doc, separators=(",", ":")).encode()


def _finite(name: str, *vals: float) -> None:
    if not all(map(isfinite, vals)):
        raise DecodeError(f"{name}: non-finite value")


def _size(name: str, got: int, want: int) -> None:
    if got != want:
        raise DecodeError(f"{name}: body is {got} bytes, expected {want}")


def peek_type(payload: bytes) -> int:
    """The message type of a payload, after checking its header."""
    if len(payload) < _HDR.size:
        raise DecodeError(f"payload of {len(payload)} bytes is shorter than the 4-byte header")
    magic, ver, t = _HDR.unpack_from(payload)
    if magic != MAGIC:
        raise DecodeError(f"bad magic {magic!r} (expected b'LP')")
    if ver not in READABLE:
        raise DecodeError(f"unsupported version {ver} (this reads {', '.join(map(str, READABLE))})")
    if t not in CORE_TYPE_NAMES and registry.of_wire(t) is None:
        raise DecodeError(f"unknown message type {t}")
    return t


def decode(payload) -> object:
    """The record/message in ``payload`` (bytes-like), or :class:`DecodeError`."""
    b = bytes(payload)
    t = peek_type(b)
    body = memoryview(b)[_HDR.size :]
    try:
        if t == IMU:
            _size("imu", len(body), _IMU.size)
            v = _IMU.unpack(body)
            _finite("imu", *v)
            return ImuSample(v[0], np.array(v[1:4]), np.array(v[4:7]))
        if t == POSE:
            _size("pose", len(body), _POSE.size)
            return _pose(_POSE.unpack(body))
        if t == IMUBATCH:
            n = _count("imubatch", body, _IMU.size)
            a = np.frombuffer(body, "<f8", 7 * n, _COUNT.size).reshape(n, 7)
            if not np.isfinite(a).all():
                raise DecodeError("imubatch: non-finite value")
            if n > 1 and not np.all(np.diff(a[:, 0]) > 0):
                raise DecodeError("imubatch: sample times are not increasing")
            a = a.copy()  # its own memory, not the payload's
            make = ImuSample.checked_in_bulk  # finite and shaped: checked above, at once
            return ImuBatch(tuple(make(r[0], r[1:4], r[4:7]) for r in a), a)
        if t == POSEBATCH:
            n = _count("posebatch", body, _POSE.size)
            return PoseBatch(
                tuple(
                    _pose(_POSE.unpack_from(body, _COUNT.size + j * _POSE.size)) for j in range(n)
                )
            )
        if t in (STATUS, ANCHORS):
            try:
                doc = json.loads(bytes(body).decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise DecodeError(f"{type_name(t)}: invalid JSON ({exc})") from None
            if not isinstance(doc, dict):
                raise DecodeError(f"{type_name(t)}: expected a JSON object")
            return doc
        if t == RAWCCD:
            if len(body) < _RAWCCD.size:
                raise DecodeError("rawccd: truncated header")
            ts, anchor, unit, n = _RAWCCD.unpack_from(body)
            _size("rawccd", len(body), _RAWCCD.size + 2 * n)
            _finite("rawccd", ts)
            return RawCcdLine(ts, anchor, unit, np.frombuffer(body, "<u2", n, _RAWCCD.size).copy())
        if t == RAWPSD:
            if len(body) < _RAWPSD.size:
                raise DecodeError("rawpsd: truncated header")
            t0, fs, n = _RAWPSD.unpack_from(body)
            _size("rawpsd", len(body), _RAWPSD.size + 16 * n)
            _finite("rawpsd", t0, fs)
            s = np.frombuffer(body, "<f4", 4 * n, _RAWPSD.size).reshape(n, 4).copy()
            if not np.all(np.isfinite(s)):
                raise DecodeError("rawpsd: non-finite sample")
            return RawPsdBlock(t0, fs, s)
        return registry.of_wire(t).decode(body)  # type: ignore[union-attr]  # peek_type: known
    except struct.error as exc:
        raise DecodeError(f"{type_name(t)}: {exc}") from None
    except (LumenposeError, ValueError) as exc:
        if isinstance(exc, DecodeError):
            raise
        raise DecodeError(f"{type_name(t)}: {exc}") from None


_check_kinds()
