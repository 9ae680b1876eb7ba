"""Device publishers: a raw frame stream (serial port, UDP, file) -> front-ends -> records.

Device frame stream, little-endian, one frame after another (byte boundaries of reads or
datagrams do not matter)::

    sync    4 bytes   b"\\xa5\\x5aLF"
    length  u32       payload bytes: at most the payload type's MAX_PAYLOAD (IMU 60,
                      RAWCCD 8192 pixels, RAWPSD 8192 samples)
    payload           one lumenpose wire message (transport/codec.py): IMU, RAWCCD or RAWPSD
    crc     u32       CRC-32 (zlib) of the payload

A device sends, in time order: IMU samples (type 1); per CCD exposure slot one RAWCCD line
per unit (type 6: same ``t`` and anchor id, ``unit`` 0..3, the line indexed from the
CCD's inner end); per PSD integration window one RAWPSD block of anode samples (type 7).

The publisher resynchronises on the sync word after garbage, a bad CRC, or a header whose
payload does not start as a device message (``LP``, version, one of the three types) or is
longer than that type's maximum (all counted): a fake header costs at most one maximum
frame of the link's time. It drops decoded records that are implausible (a time not finite,
behind the source's newest or far ahead of it; IMU values beyond the sensor's range;
counted as ``implausible``), runs the raw-signal front-ends
(``lumenpose.sensors.ccd_line.detect_spots``, ``lumenpose.sensors.psd_signal.Demodulator``)
and publishes IMU samples, CCD detections and PSD
observations on the agent's keys, as the simulated publisher does (plus ``raw/ccd`` and
``raw/psd`` with ``--publish-raw``), serves the anchor map, and publishes its counters as
JSON on ``<agent>/device/status`` once a second.
"""

from __future__ import annotations

import logging
import socket
import struct
import sys
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from lumenpose.sensors.ccd_line import (
    OK,
    STATUS_NAMES,
    Exposure,
    LineSensorSpec,
    detect_spots,
    simulate_lines,
    spot_electrons,
)
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import transform_to
from lumenpose.sensors.imu import ImuSpec
from lumenpose.sensors.layouts import Layout
from lumenpose.sensors.lccd import LinearCcdSensor
from lumenpose.sensors.psd import PsdCamera
from lumenpose.sensors.psd_signal import Demodulator, simulate_receiver
from lumenpose.sensors.records import CcdDetection, ImuSample, PsdObservation

from . import codec
from .clocks import SourceClock
from .ratelog import RateLimitedLog

log = logging.getLogger("lumenpose.device")

SYNC = b"\xa5\x5aLF"
_LEN = struct.Struct("<I")
MAX_LINE_PIXELS = MAX_BLOCK_SAMPLES = 8192
#: the longest payload of each type a device sends (codec: header 4 bytes + body)
MAX_PAYLOAD = {
    codec.IMU: 4 + 56,
    codec.RAWCCD: 4 + 15 + 2 * MAX_LINE_PIXELS,
    codec.RAWPSD: 4 + 20 + 16 * MAX_BLOCK_SAMPLES,
}


def encode_frame(payload: bytes) -> bytes:
    return SYNC + _LEN.pack(len(payload)) + payload + _LEN.pack(zlib.crc32(payload))


@dataclass
class FrameReader:
    """Incremental frame parser: ``feed(bytes)`` returns the complete payloads so far."""

    frames: int = 0
    crc_errors: int = 0
    bad_lengths: int = 0
    skipped_bytes: int = 0  # bytes dropped while looking for the sync word
    _buf: bytearray = field(default_factory=bytearray, repr=False)

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        out = []
        while True:
            i = buf.find(SYNC)
            if i < 0:  # keep a possible partial sync word
                keep = len(SYNC) - 1
                if len(buf) > keep:
                    self.skipped_bytes += len(buf) - keep
                    del buf[: len(buf) - keep]
                return out
            if i:
                self.skipped_bytes += i
                del buf[:i]
            if len(buf) < 12:  # sync, length, and the payload's own 4-byte header
                return out
            (n,) = _LEN.unpack_from(buf, 4)
            lp = buf[8:10] == codec.MAGIC and buf[10] in codec.READABLE
            kind = buf[11] if lp else None
            if not 4 <= n <= MAX_PAYLOAD.get(kind, -1):  # type: ignore[arg-type]  # None: none
                self.bad_lengths += 1
                self.skipped_bytes += 1
                del buf[:1]
                continue
            if len(buf) < 12 + n:
                return out
            payload = bytes(buf[8 : 8 + n])
            (crc,) = _LEN.unpack_from(buf, 8 + n)
            if zlib.crc32(payload) != crc:
                self.crc_errors += 1
                self.skipped_bytes += 1
                del buf[:1]  # the sync word may have been data: look again one byte on
                continue
            del buf[: 12 + n]
            self.frames += 1
            out.append(payload)

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)


# -- front-ends ------------------------------------------------------------------------------
def unit_signs(sensor: LinearCcdSensor) -> np.ndarray:
    """Line coordinate = sign * reading: the line is indexed from the CCD's inner end, while
    readings are signed coordinates along the sensor axis (negative for units 3 and 4)."""
    return np.array([np.sign(u.ccd_out @ u.axis - u.ccd_in @ u.axis) for u in sensor.units])


@dataclass
class CcdFrontEnd:
    """RAWCCD lines -> CCD detections: lines of one exposure (same ``t``, anchor) are grouped;
    a group is complete when every unit has sent its line, or when a later exposure starts
    (a unit that sent nothing is a dead unit: NaN)."""

    sensor: LinearCcdSensor = field(default_factory=LinearCcdSensor.paper)
    spec: LineSensorSpec = field(default_factory=LineSensorSpec)
    method: str = "centroid"
    sigma_floor_m: float = 1e-7
    counts: dict = field(  # lines per spot status, and exposures with no reading at all
        default_factory=lambda: {name: 0 for name in (*STATUS_NAMES.values(), "empty")}
    )
    _groups: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._signs = unit_signs(self.sensor)

    def add(self, line: codec.RawCcdLine) -> list[CcdDetection]:
        n = self.sensor.n_units
        if not 0 <= line.unit < n:
            raise InputError(f"rawccd: unit {line.unit} but the sensor has {n} units")
        if line.pixels.size != self.spec.n_pixels:
            raise InputError(
                f"rawccd: {line.pixels.size} pixels, the line has {self.spec.n_pixels}"
            )
        out = [self._detect(k) for k in sorted(k for k in self._groups if k[0] < line.t_s)]
        group = self._groups.setdefault((line.t_s, line.anchor_id), {})
        if line.unit in group:
            raise InputError(f"rawccd: unit {line.unit} twice in the exposure at t={line.t_s}")
        group[line.unit] = line.pixels
        if len(group) == n:
            out.append(self._detect((line.t_s, line.anchor_id)))
        return [d for d in out if d is not None]

    def flush(self) -> list[CcdDetection]:
        out = [self._detect(k) for k in sorted(self._groups)]
        return [d for d in out if d is not None]

    def _detect(self, k) -> CcdDetection | None:
        group = self._groups.pop(k)
        units = sorted(group)
        res = detect_spots(np.stack([group[u] for u in units]), self.spec, self.method)
        for s in res.status:
            self.counts[STATUS_NAMES[int(s)]] += 1
        readings = np.full(self.sensor.n_units, np.nan)
        readings[units] = res.reading_m * self._signs[units]
        ok = res.status == OK
        if not ok.any():
            self.counts["empty"] += 1
            return None
        sigma = max(self.sigma_floor_m, float(np.max(res.sigma_m[ok])))
        return CcdDetection(k[0], k[1], readings, sigma)


@dataclass
class PsdFrontEnd:
    """RAWPSD blocks -> PSD observations: I/Q demodulation per window, emitters above
    ``min_snr`` (summed anode amplitudes over their noise), undistorted through the lens
    model, covariances carried through the undistortion's Jacobian."""

    layout: Layout
    camera: PsdCamera = field(default_factory=PsdCamera.paper)
    fs_hz: float = 50_000.0
    window_s: float = 0.01
    min_snr: float = 20.0
    gains: np.ndarray | None = None
    blocks: int = 0
    below_snr: int = 0

    def __post_init__(self) -> None:
        has_f = np.isfinite(self.layout.freqs_hz)
        if not has_f.any():
            raise InputError("PSD front-end: the layout has no emitter frequencies (freq_hz)")
        self._ids = self.layout.ids[has_f]
        self.demod = Demodulator(
            self.layout.freqs_hz[has_f], self.fs_hz, self.window_s, gains=self.gains
        )

    def add(self, blk: codec.RawPsdBlock) -> list[PsdObservation]:
        if abs(blk.fs_hz - self.fs_hz) > 1e-6 * self.fs_hz:
            raise InputError(
                f"rawpsd: sampled at {blk.fs_hz} Hz, the front-end expects {self.fs_hz}"
            )
        if blk.samples_v.shape[0] < self.demod.n:
            raise InputError(
                f"rawpsd: {blk.samples_v.shape[0]} samples, one window needs {self.demod.n}"
            )
        self.blocks += 1
        res = self.demod.process(blk.samples_v, blk.t0_s)
        out = []
        for w in range(len(res.t_s)):
            noise = np.sqrt(np.sum(res.sigma_amp_v[w] ** 2))
            seen = res.amplitudes_v[w].sum(axis=1) > self.min_snr * noise
            self.below_snr += int(np.count_nonzero(~seen))
            if not seen.any():
                continue
            m, cov = self._undistort(res.impacts_m[w, seen], res.covariances_m2[w, seen])
            out.append(PsdObservation(res.t_s[w], self._ids[seen], m, cov))
        return out

    def _undistort(self, m: np.ndarray, cov: np.ndarray):
        cam = self.camera
        if not cam.has_distortion:
            return m, cov
        u = cam.undistort(m)
        h = 1e-7
        J = np.empty((len(m), 2, 2))
        for j in range(2):
            d = np.zeros(2)
            d[j] = h
            J[:, :, j] = (cam.undistort(m + d) - cam.undistort(m - d)) / (2 * h)
        return u, J @ cov @ J.transpose(0, 2, 1)


# -- a simulated device ----------------------------------------------------------------------
def simulated_frames(
    scenario, seed: int = 0, exposure: Exposure | None = None, spec: LineSensorSpec | None = None
) -> Iterator[tuple[float, bytes]]:
    """``(send_time_s, frame)`` of a device flying ``scenario``, in send order: its IMU
    samples, and per optical record the raw data a real device would send - the CCD lines
    of that exposure (spots at the exact readings of the true pose, photon statistics from
    ``exposure`` and the 1/d^2 law), or the anode samples of that PSD window (the emitters
    in view through the lens model; sent when the window ends)."""
    from lumenpose.sensors.scenario import sensor_pose

    rng = np.random.default_rng(seed)
    exposure = exposure or Exposure()
    spec = spec or LineSensorSpec()
    cfg = scenario.config
    lay = scenario.layout
    items: list[tuple[float, int, bytes]] = []
    for k, r in enumerate(scenario.records):
        if isinstance(r, ImuSample):
            items.append((r.t_s, k, codec.encode(r)))
            continue
        R, p = sensor_pose(cfg, r.t_s)
        if isinstance(r, CcdDetection):
            sensor = scenario.ccd_sensor
            X = transform_to(R, p, lay.position(r.anchor_id)[None])
            s, valid = sensor.project(X)
            s = np.where(valid[0] & r.valid, s[0], np.nan) * unit_signs(sensor)
            n_e = spot_electrons(exposure, float(np.linalg.norm(X)))
            lines = simulate_lines(spec, s, n_e, rng, exposure.lsf_sigma_px, exposure.background_e)
            for u, line in enumerate(lines):
                items.append(
                    (r.t_s, k, codec.encode(codec.RawCcdLine(r.t_s, r.anchor_id, u, line)))
                )
        else:
            w = cfg.psd.window_s
            ids = r.emitter_ids if cfg.psd.mode == "sequential" else lay.ids
            idx = [int(np.flatnonzero(lay.ids == i)[0]) for i in ids]
            v, _, _, _ = simulate_receiver(
                scenario.psd_camera, R, p, lay.positions_m[idx], lay.freqs_hz[idx], w, rng
            )
            blk = codec.RawPsdBlock(r.t_s - w / 2, 50_000.0, v.astype(np.float32))
            items.append((r.t_s + w / 2, k, codec.encode(blk)))
    items.sort(key=lambda x: (x[0], x[1]))
    for t, _, payload in items:
        yield t, encode_frame(payload)


# -- sources ---------------------------------------------------------------------------------
def open_source(spec: str, timeout_s: float = 0.05):
    """``file:PATH``, ``serial:PORT[@BAUD]`` (pyserial; a pty works) or ``udp:HOST:PORT``
    (bind and receive). Returns ``(read() -> bytes | None, close())``; ``None``: the end."""
    kind, _, rest = spec.partition(":")
    if kind == "file":
        f = open(rest, "rb")  # noqa: SIM115 - closed by the returned close()
        return (lambda: f.read(65536) or None), f.close
    if kind == "serial":
        import serial

        port, _, baud = rest.partition("@")
        ser = serial.serial_for_url(port, baudrate=int(baud or 921_600), timeout=timeout_s)
        return (lambda: ser.read(65536)), ser.close
    if kind == "udp":
        host, _, port = rest.rpartition(":")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        sock.bind((host or "127.0.0.1", int(port)))
        sock.settimeout(timeout_s)

        def read() -> bytes:
            try:
                return sock.recv(65536)
            except TimeoutError:
                return b""

        return read, sock.close
    raise InputError(
        f"--source must be file:PATH, serial:PORT[@BAUD] or udp:HOST:PORT, got {spec!r}"
    )


@dataclass
class DeviceCounters:
    imu: int = 0
    raw_ccd: int = 0
    raw_psd: int = 0
    ccd: int = 0
    psd: int = 0
    refused: int = 0  # payloads that did not decode or a front-end refused
    unexpected: int = 0  # valid messages a device does not send (pose, status, ...)
    implausible: int = 0  # decoded, but a time or an IMU value no device gives
    clock_resets: int = 0  # the device's clock started again (a reboot): a new session


class DevicePipeline:
    """Bytes in, records out (no zenoh): what the publisher runs, testable on its own.

    Each message kind's times go through a :class:`~.clocks.SourceClock` (finite, in order,
    at most 10 s ahead; a consistent jump is the device's new clock); IMU samples beyond
    ``imu``'s range are dropped too. After a new clock :attr:`clock_reset` is set until the
    caller clears it (the publisher starts a new session)."""

    def __init__(self, front_end: CcdFrontEnd | PsdFrontEnd, imu: ImuSpec | None = None):
        self.fe = front_end
        self.imu = imu
        self.reader = FrameReader()
        self.counters = DeviceCounters()
        self.clocks = {k: SourceClock() for k in ("imu", "raw/ccd", "raw/psd")}
        self.clock_reset = False
        self.warn = RateLimitedLog(log)

    def feed(self, data: bytes) -> list[tuple[str, object, bytes]]:
        """``(kind, record, payload)`` for every record ready: kind ``imu|ccd|psd`` (records)
        or ``raw/ccd|raw/psd`` (the raw messages themselves)."""
        out = []
        for payload in self.reader.feed(data):
            try:
                msg = codec.decode(payload)
                out += self._dispatch(msg, payload)
            except (codec.DecodeError, InputError) as exc:
                self.counters.refused += 1
                self.warn(logging.WARNING, "refused", "refused a device payload: %s", exc)
        return out

    def status(self) -> dict:
        """Every counter: records, the frame reader's damage, the front-end's own."""
        r = self.reader
        d = dict(self.counters.__dict__)
        d.update(
            frames=r.frames,
            crc_errors=r.crc_errors,
            bad_lengths=r.bad_lengths,
            skipped_bytes=r.skipped_bytes,
        )
        if isinstance(self.fe, CcdFrontEnd):
            d["spots"] = dict(self.fe.counts)
        else:
            d["below_snr"] = self.fe.below_snr
        return d

    def flush(self) -> list[tuple[str, object, bytes]]:
        recs = self.fe.flush() if isinstance(self.fe, CcdFrontEnd) else []
        self.counters.ccd += len(recs)
        return [("ccd", d, codec.encode(d)) for d in recs]

    def _plausible(self, kind: str, msg) -> bool:
        t = msg.t0_s if kind == "raw/psd" else msg.t_s
        why = self.clocks[kind].check(t)
        if why is None and kind == "imu" and self.imu is not None:
            if not self.imu.in_range(msg.gyro_rad_s, msg.accel_m_s2):
                why = "beyond the IMU's range"
        if why is not None:
            self.counters.implausible += 1
            self.warn(logging.WARNING, "implausible", "device %s record at t = %r dropped: %s",
                      kind, t, why)  # fmt: skip
            return False
        if self.clocks[kind].rebased:
            self.counters.clock_resets += 1
            self.clock_reset = True
            for other in self.clocks.values():  # one device, one clock
                other.newest_s = None
            self.clocks[kind].newest_s = t
            log.warning("device clock started again at t = %g s (a reboot?): new session", t)
        return True

    def _dispatch(self, msg, payload: bytes) -> list[tuple[str, object, bytes]]:
        c = self.counters
        kind = {ImuSample: "imu", codec.RawCcdLine: "raw/ccd", codec.RawPsdBlock: "raw/psd"}
        if type(msg) in kind and not self._plausible(kind[type(msg)], msg):
            return []
        if isinstance(msg, ImuSample):
            c.imu += 1
            return [("imu", msg, payload)]
        if isinstance(msg, codec.RawCcdLine) and isinstance(self.fe, CcdFrontEnd):
            c.raw_ccd += 1
            recs = self.fe.add(msg)
            c.ccd += len(recs)
            return [("raw/ccd", msg, payload)] + [("ccd", d, codec.encode(d)) for d in recs]
        if isinstance(msg, codec.RawPsdBlock) and isinstance(self.fe, PsdFrontEnd):
            c.raw_psd += 1
            recs = self.fe.add(msg)
            c.psd += len(recs)
            return [("raw/psd", msg, payload)] + [("psd", o, codec.encode(o)) for o in recs]
        c.unexpected += 1
        self.warn(logging.WARNING, "unexpected", "device sent a %s message; ignored",
                  type(msg).__name__)  # fmt: skip
        return []


def device_config(settings, config_flags: dict, flags: dict, name: str | None = None):
    """The agent a device publisher serves: ``[agent]`` of ``--config`` (else a CCD or PSD
    unit, ``--sensor``'s, in the paper's room with a BMI088), the config file's agent
    flags, the calibration (and agent ``name``'s in it), the command line's flags, in that
    order (:mod:`.configfile`)."""
    from dataclasses import asdict

    from lumenpose.sensors.imu import INSTANTANEOUS, ImuSpec
    from lumenpose.sensors.layouts import ccd_paper_layout, psd_paper_layout

    base = settings.agent
    if base is None:
        kind = flags.get("kind", config_flags.get("kind", "ccd"))
        layout = ccd_paper_layout() if kind == "ccd" else psd_paper_layout()
        base = {"imu": asdict(ImuSpec.bmi088()), "imu_semantics": INSTANTANEOUS,
                "anchors": layout.entries(), "sensors": [{"kind": kind}]}  # fmt: skip
    return settings.config(base, config_flags, flags, name=name)


def run_device_publisher(args) -> int:
    """``lumenpose publish-device``: read the source until its end (file), ``--max-s`` or
    SIGINT/SIGTERM; publish; serve the anchor map; status once a second."""
    import json

    from .anchors import map_doc, new_session
    from .configfile import ConfigError, from_args
    from .publisher import agent_publishers
    from .session import announce_ready, session_from_args, stop_event

    if args.source.startswith("usdlog:"):
        from .usdlog_publisher import run_log_publisher

        return run_log_publisher(args)
    stop = stop_event()
    cfg = device_config(*from_args(args), name=args.agent)
    main = cfg.sensors[0]
    if main.kind not in ("ccd", "psd"):
        raise ConfigError(f"publish-device: a {main.kind} device has no front end (ccd, psd)")
    fe = CcdFrontEnd(main.spec) if main.kind == "ccd" else PsdFrontEnd(cfg.layout, main.spec)
    pipe = DevicePipeline(fe, cfg.imu)

    def session_map() -> bytes:  # a new session: on start, and when the device reboots
        return codec.encode_json(codec.ANCHORS, map_doc(cfg, new_session()))

    anchors = session_map()
    try:
        read, close = open_source(args.source)
    except OSError as exc:  # no such file / port, address in use: say which, exit 2
        print(f"publish-device: cannot open {args.source}: {exc}", file=sys.stderr)
        return 2
    t_end = time.monotonic() + args.max_s if args.max_s else None
    speed = args.speed if args.source.startswith("file:") else 0.0
    with session_from_args(args) as s:
        extra = {"raw/ccd": codec.RAWCCD, "raw/psd": codec.RAWPSD, "device/status": codec.STATUS}
        pubs = agent_publishers(s, args.prefix, args.agent, lambda: anchors, extra)
        time.sleep(args.startup_s)
        pubs["anchors"].put(anchors)
        token = announce_ready(s, args.prefix, "device")  # noqa: F841 - reading from now on
        t_wall0 = t_rec0 = None
        next_status = time.monotonic() + 1.0

        def publish(items) -> None:
            nonlocal t_wall0, t_rec0, anchors
            if pipe.clock_reset:  # the device rebooted: its records start a new session
                pipe.clock_reset, anchors = False, session_map()
                pubs["anchors"].put(anchors)
                t_wall0 = None
            for kind, rec, payload in items:
                if kind.startswith("raw/") and not args.publish_raw:
                    continue
                if speed > 0 and kind == "imu":  # pace a file by its IMU clock
                    if t_wall0 is None:
                        t_wall0, t_rec0 = time.monotonic(), rec.t_s
                    wait = t_wall0 + (rec.t_s - t_rec0) / speed - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                pubs[kind].put(payload)

        try:
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                try:
                    data = read()
                except OSError as exc:  # a serial device gone: say so, keep the counts
                    log.error("source %s: %s", args.source, exc)
                    break
                if data is None:
                    break
                publish(pipe.feed(data))
                now = time.monotonic()
                if now >= next_status:
                    doc = {"agent": args.agent, "source": args.source} | pipe.status()
                    pubs["device/status"].put(codec.encode_json(codec.STATUS, doc))
                    pubs["anchors"].put(anchors)
                    log.info("device %s", json.dumps(doc))
                    next_status = now + 1.0
            publish(pipe.flush())
            doc = {"agent": args.agent, "source": args.source, "final": True} | pipe.status()
            pubs["device/status"].put(codec.encode_json(codec.STATUS, doc))
            print(json.dumps(doc), flush=True)
            time.sleep(0.2)
        finally:
            close()
    return 0
