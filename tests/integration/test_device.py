"""Device publishers: frame stream parsing, raw-signal front-ends, and the publisher process
driven through a pseudo-terminal (pyserial) and a loopback UDP socket."""

import json
import os
import pty
import signal
import socket
import threading
import time
import tty

import numpy as np
import pytest
from procs import DEADLINE_S, wait_done, wait_until

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.records import CcdDetection, ImuSample
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.transport import codec
from lumenpose.transport.device import (
    MAX_PAYLOAD,
    SYNC,
    CcdFrontEnd,
    DevicePipeline,
    FrameReader,
    PsdFrontEnd,
    encode_frame,
    simulated_frames,
)


@pytest.fixture(scope="module")
def ccd_walk():
    sc = simulate(preset("walk", "ccd", 3.0), seed=21)
    return sc, list(simulated_frames(sc, seed=4))


@pytest.fixture(scope="module")
def psd_walk():
    sc = simulate(preset("walk", "psd", 3.0), seed=22)
    return sc, list(simulated_frames(sc, seed=5))


def _records(pipe: DevicePipeline, blob: bytes, chunk: int = 4096) -> list:
    out = []
    for i in range(0, len(blob), chunk):
        out += [r for k, r, _ in pipe.feed(blob[i : i + chunk]) if not k.startswith("raw/")]
    return out + [r for _, r, _ in pipe.flush()]


def test_frame_reader_resyncs_and_counts_every_kind_of_damage():
    payloads = [
        codec.encode(ImuSample(0.001 * k, np.zeros(3), np.array([0, 0, 9.81]))) for k in range(6)
    ]
    good = [encode_frame(p) for p in payloads]
    bad_crc = bytearray(good[2])
    bad_crc[-6] ^= 0xFF  # a payload byte: the CRC no longer matches
    huge = good[3][:4] + (2**21).to_bytes(4, "little") + good[3][8:]  # impossible length
    blob = good[0] + b"garbage!" + good[1] + bytes(bad_crc) + huge + good[4] + good[5][:-3]
    r = FrameReader()
    got = []
    for i in range(0, len(blob), 7):  # arbitrary read boundaries
        got += r.feed(blob[i : i + 7])
    # frames 0, 1 and 4 survive; 2 (CRC) and 3 (length) are dropped; 5 is incomplete
    assert got == [payloads[0], payloads[1], payloads[4]]
    assert (r.frames, r.crc_errors, r.bad_lengths) == (3, 1, 1)
    assert r.skipped_bytes >= len(b"garbage!")
    assert r.pending_bytes == len(good[5]) - 3
    assert r.feed(good[5][-3:]) == [payloads[5]]


def test_a_fake_header_costs_at_most_one_maximum_frame():
    """A length beyond its payload type's maximum, a type no device sends, a payload that
    is not a lumenpose message: each header is refused at once, and the frames right after
    it come through (the old reader waited for up to 1 MiB of the link on each)."""
    payloads = [
        codec.encode(ImuSample(0.001 * k, np.zeros(3), np.array([0, 0, 9.81]))) for k in range(4)
    ]

    def header(n: int, head: bytes) -> bytes:
        return SYNC + n.to_bytes(4, "little") + head

    fakes = [
        header(1 << 20, b"LP\x01\x01"),  # an IMU sample of 1 MiB
        header(MAX_PAYLOAD[codec.IMU] + 1, b"LP\x01\x01"),  # one byte over
        header(200, b"LP\x01\x04"),  # a POSE: devices send none
        header(60, b"XX\x01\x01"),  # not a lumenpose payload
    ]
    r = FrameReader()
    blob = b"".join(f + encode_frame(p) for f, p in zip(fakes, payloads, strict=True))
    assert r.feed(blob) == payloads
    assert r.bad_lengths == 4 and r.pending_bytes == 0
    assert MAX_PAYLOAD[codec.RAWPSD] < 140_000  # 2 s of a 72 kB/s link, at most


def test_ccd_front_end_recovers_the_readings_and_a_silent_unit_is_a_dead_unit(ccd_walk):
    sc, frames = ccd_walk
    truth = {(r.t_s, r.anchor_id): r for r in sc.optical_records()}
    recs = _records(DevicePipeline(CcdFrontEnd()), b"".join(f for _, f in frames))
    dets = [r for r in recs if isinstance(r, CcdDetection)]
    assert len(dets) >= 0.95 * len(truth)  # some far spots are too faint
    d = np.concatenate([r.readings_m - truth[(r.t_s, r.anchor_id)].readings_m for r in dets])
    d = d[np.isfinite(d)]
    # scenario readings carry 1 um noise; the line adds the centroid's ~0.7 um (raw-signal issue)
    assert np.sqrt(np.mean(d**2)) < 2.5e-6 and np.median(np.abs(d)) < 1.5e-6
    # unit 2 of every exposure never arrives: the detection comes out when the next starts
    fe = CcdFrontEnd()
    out = []
    for _, f in frames:
        msg = codec.decode(f[8:-4])
        if isinstance(msg, codec.RawCcdLine) and msg.unit != 2:
            out += fe.add(msg)
    out += fe.flush()
    assert len(out) >= 0.9 * len(dets) and all(np.isnan(r.readings_m[2]) for r in out)


def test_front_ends_refuse_malformed_raw_data_precisely():
    fe = CcdFrontEnd()
    with pytest.raises(InputError, match="unit 7"):
        fe.add(codec.RawCcdLine(0.0, 1, 7, np.zeros(3648, np.uint16)))
    with pytest.raises(InputError, match="100 pixels"):
        fe.add(codec.RawCcdLine(0.0, 1, 0, np.zeros(100, np.uint16)))
    fe.add(codec.RawCcdLine(0.0, 1, 0, np.zeros(3648, np.uint16)))
    with pytest.raises(InputError, match="twice"):
        fe.add(codec.RawCcdLine(0.0, 1, 0, np.zeros(3648, np.uint16)))
    sc = simulate(preset("hover", "psd", 0.1), seed=1)
    pe = PsdFrontEnd(sc.layout, sc.psd_camera)
    with pytest.raises(InputError, match="expects 50000"):
        pe.add(codec.RawPsdBlock(0.0, 10_000.0, np.zeros((500, 4), np.float32)))
    with pytest.raises(InputError, match="one window needs 500"):
        pe.add(codec.RawPsdBlock(0.0, 50_000.0, np.zeros((100, 4), np.float32)))
    # a bad payload inside a stream is counted and the records around it survive
    pipe = DevicePipeline(CcdFrontEnd())
    imu = codec.encode(ImuSample(1.0, np.zeros(3), np.zeros(3)))
    bad = encode_frame(codec.encode(codec.RawCcdLine(1.0, 1, 9, np.zeros(3648, np.uint16))))
    junk = encode_frame(b"LP\x01\x63")  # a CRC-valid frame of a type no device sends
    out = pipe.feed(encode_frame(imu) + bad + junk + encode_frame(imu))
    assert [k for k, _, _ in out] == ["imu", "imu"] and pipe.counters.refused == 1
    assert pipe.reader.bad_lengths == 1  # the junk: refused by its header


def test_device_records_fuse_like_the_simulated_ones(ccd_walk, psd_walk):
    for (sc, frames), fe, bound_m in (
        (ccd_walk, CcdFrontEnd(), 0.5e-3),
        (psd_walk, PsdFrontEnd(psd_walk[0].layout, psd_walk[0].psd_camera), 5e-3),
    ):
        recs = _records(DevicePipeline(fe), b"".join(f for _, f in frames))
        ekf = EkfEstimator(FusionConfig.from_scenario(sc))
        tr = ekf.run(recs)
        assert not ekf.refused
        acc = ate(tr, sc.truth_at, 1.5)
        assert acc.pos_rmse_m < bound_m and 2.0 < acc.nees_mean < 12.0


def _collect(net, agent: str):
    """Subscribe to an agent's records; returns (session, received lists by kind)."""
    got = {k: [] for k in ("imu", "ccd", "psd", "lighthouse", "anchors", "device/status")}
    s = net.session()
    for kind, box in got.items():
        s.declare_subscriber(
            f"{net.prefix}/{agent}/{kind}", lambda smp, box=box: box.append(bytes(smp.payload))
        )
    return s, got


def _wait_final(got) -> dict:
    def final():
        return next((d for d in map(codec.decode, got["device/status"]) if d.get("final")), None)

    return wait_until(final, "the device publisher's final status")


def _n_imu(frames) -> int:
    return sum(1 for fr in frames if fr[1][11] == codec.IMU)


def _reference(fe, frames) -> dict:
    pipe = DevicePipeline(fe)
    out = {"imu": [], "ccd": [], "psd": []}
    for k, _, payload in pipe.feed(b"".join(f for _, f in frames)) + pipe.flush():
        if k in out:
            out[k].append(payload)
    return out


@pytest.mark.long  # ~4 s of CPU: make test-long (make test stays in 4 min)
def test_publish_device_over_a_pseudo_terminal(net, psd_walk):
    sc, frames = psd_walk
    master, slave = pty.openpty()
    tty.setraw(slave)  # binary-clean before anyone reads
    port = os.ttyname(slave)
    s = None
    try:
        p = net.spawn(
            "publish-device", "--source", f"serial:{port}@921600", "--sensor", "psd",
            "--agent", "dev1", *net.flags(listen=True), "--max-s", "60", "--startup-s", "2",
        )  # fmt: skip
        net.listening()
        s, got = _collect(net, "dev1")  # within the publisher's 2 s start-up wait

        def feed():
            for _, f in frames:
                os.write(master, f)

        writer = threading.Thread(target=feed, daemon=True)
        writer.start()
        writer.join(DEADLINE_S)
        wait_until(lambda: len(got["imu"]) >= _n_imu(frames), "every IMU sample published")
        os.close(master)  # the device goes away: the publisher flushes and exits
        master = None
        assert wait_done(p, 30) == 0
        final = _wait_final(got)
    finally:
        if master is not None:
            os.close(master)
        os.close(slave)
        if s is not None:
            s.close()
    ref = _reference(PsdFrontEnd(sc.layout, sc.psd_camera), frames)
    assert final["frames"] == len(frames) and final["crc_errors"] == 0
    assert got["imu"] == ref["imu"] and got["psd"] == ref["psd"]  # bit-identical, none lost
    assert len(ref["psd"]) == len(sc.optical_records())


def test_publish_device_over_loopback_udp_with_a_corrupted_datagram(net, ccd_walk):
    sc, frames = ccd_walk
    frames = [fr for fr in frames if fr[0] < 1.0]  # 1 s: 6 MB of line images
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        udp_port = probe.getsockname()[1]
    s = None
    try:
        p = net.spawn(
            "publish-device", "--source", f"udp:127.0.0.1:{udp_port}", "--sensor", "ccd",
            "--agent", "dev2", *net.flags(listen=True), "--max-s", "60", "--startup-s", "2",
        )  # fmt: skip
        net.listening()
        s, got = _collect(net, "dev2")
        net.wait_ready(s, {"device": 1})  # past its start-up wait: it reads the socket now
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            broken = bytearray(frames[10][1])
            broken[20] ^= 0x55
            tx.sendto(bytes(broken), ("127.0.0.1", udp_port))  # counted, not fused
            for k, (_, f) in enumerate(frames):
                tx.sendto(f, ("127.0.0.1", udp_port))
                if k % 10 == 0:  # a device's pace, not a flood: bursts of ~70 kB stay
                    time.sleep(0.002)  # inside the default 208 kB socket buffer
        wait_until(lambda: len(got["imu"]) >= _n_imu(frames), "every IMU sample published")
        p.send_signal(signal.SIGINT)
        assert wait_done(p, 20) == 0
        final = _wait_final(got)
    finally:
        if s is not None:
            s.close()
    ref = _reference(CcdFrontEnd(), frames)
    assert final["crc_errors"] == 1 and final["frames"] == len(frames)
    assert got["imu"] == ref["imu"] and got["ccd"] == ref["ccd"]
    assert json.loads(json.dumps(final))["spots"]["ok"] > 0


@pytest.mark.long  # ~4 s of CPU: make test-long (make test stays in 4 min)
def test_device_frames_file_is_published_to_its_end(net, tmp_path, capsys, monkeypatch):
    from lumenpose.transport.cli import main

    path = tmp_path / "psd.lpf"
    args = ["--sensor", "psd", "--scenario", "hover", "--duration", "1", "--seed", "3"]
    assert main(["device-frames", *args, str(tmp_path / "quiet.lpf")]) == 0
    assert "frame/s" not in capsys.readouterr().err  # no bar when stderr is not a terminal
    monkeypatch.setenv("LUMENPOSE_PROGRESS", "1")
    assert main(["device-frames", *args, str(path)]) == 0
    assert "device-frames" in capsys.readouterr().err  # the bar, forced on
    assert path.read_bytes() == (tmp_path / "quiet.lpf").read_bytes()  # seeded: same stream
    p = net.spawn(
        "publish-device", "--source", f"file:{path}", "--sensor", "psd", "--agent", "dev3",
        "--speed", "0", *net.flags(listen=True), "--startup-s", "2", "--max-s", "60",
    )  # fmt: skip
    net.listening()
    s, got = _collect(net, "dev3")
    try:
        assert wait_done(p, DEADLINE_S) == 0  # the end of the file ends the publisher
        final = _wait_final(got)
    finally:
        s.close()
    assert final["imu"] == 1000 and final["psd"] == 100 == len(got["psd"])
    assert final["crc_errors"] == final["refused"] == final["skipped_bytes"] == 0


def test_config_toml_sets_a_commands_flags_and_bad_sources_fail_clearly(tmp_path, capsys):
    from lumenpose.transport.cli import main

    toml = tmp_path / "lumenpose.toml"
    toml.write_text(
        'sensor = "ccd"\nduration = 9.0\n\n[device-frames]\nsensor = "psd"\n'
        'scenario = "hover"\nduration = 0.5\n'
    )
    out = tmp_path / "f.lpf"
    assert main(["--config", str(toml), "device-frames", str(out)]) == 0
    r = FrameReader()
    kinds = [codec.peek_type(p) for p in r.feed(out.read_bytes())]
    assert kinds.count(codec.IMU) == 500 and kinds.count(codec.RAWPSD) == 50  # psd, 0.5 s
    assert main(["--config", str(toml), "device-frames", "--duration", "0.2", str(out)]) == 0
    assert [codec.peek_type(p) for p in FrameReader().feed(out.read_bytes())].count(1) == 200
    capsys.readouterr()
    toml.write_text(f'[publish-device]\nsource = "file:{tmp_path}/missing.lpf"\n')
    assert main(["--config", str(toml), "publish-device"]) == 2
    assert "cannot open file:" in capsys.readouterr().err
    assert main(["publish-device"]) == 2  # no --source anywhere
    assert "needs --source" in capsys.readouterr().err
    assert main(["fuse", "--nice", "-5"]) == 2  # a process can lower its priority, not raise it
    assert "--nice: 0 or more" in capsys.readouterr().err


@pytest.mark.long  # ~7 s of CPU: make test-long (make test stays in 4 min)
def test_publish_device_reads_a_crazyflie_log_as_if_live(net, tmp_path):
    """``--source usdlog:PATH``: a Crazyflie log (a simulated flight written as one) is
    published to its end, every IMU sample and sweep on its key, with a map whose stations
    and IMU make an EKF of the received records land on the truth."""
    from lumenpose.sensors.bitcraze import FIRMWARE_IMU, write_simulated_flight
    from lumenpose.sensors.imu import INSTANTANEOUS
    from lumenpose.sensors.records import LighthouseSweep
    from lumenpose.transport.anchors import config_from_doc

    sc = simulate(preset("walk", "lighthouse", 5.0, imu_rate_hz=100.0,
                         imu_semantics=INSTANTANEOUS, imu_errors=FIRMWARE_IMU), 6)  # fmt: skip
    write_simulated_flight(sc, tmp_path, scale=1.0)
    p = net.spawn(
        "publish-device", "--source", f"usdlog:{tmp_path / 'log00'}", "--agent", "cf1",
        "--speed", "0", *net.flags(listen=True), "--startup-s", "2", "--max-s", "60",
    )  # fmt: skip
    net.listening()
    s, got = _collect(net, "cf1")
    try:
        assert wait_done(p, DEADLINE_S) == 0
        final = _wait_final(got)
    finally:
        s.close()
    n_sweeps = sum(isinstance(r, LighthouseSweep) for r in sc.records)
    assert final["published"] == {"imu": len(got["imu"]), "lighthouse": len(got["lighthouse"])}
    assert len(got["imu"]) == 500 and 0.9 * n_sweeps < len(got["lighthouse"]) <= n_sweeps
    cfg = config_from_doc(codec.decode(got["anchors"][-1]))
    recs = sorted(map(codec.decode, got["imu"] + got["lighthouse"]), key=lambda r: r.t_s)
    tr = EkfEstimator(cfg).run(recs)
    late = [k for k, t in enumerate(tr.t_s) if t > 1.0]
    err = [np.linalg.norm(tr.p_m[k] - sc.trajectory.pose(tr.t_s[k])[1]) for k in late]
    assert len(late) > 600 and np.sqrt(np.mean(np.square(err))) < 3e-3  # 1.2 mm seen
