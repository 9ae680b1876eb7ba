"""Bring up your own sensor board: frame its raw data, run the front-ends, fuse the records.

    python examples/device_stream.py [--sensor ccd|psd] [--duration 3] [--out frames.lpf]

What a device sends (transport/device.py, README "Device frame stream"): frames of
``encode_frame(codec.encode(msg))`` with ``msg`` an ``ImuSample``, a ``codec.RawCcdLine``
per CCD unit and exposure, or a ``codec.RawPsdBlock`` of anode samples. Here a simulated
board makes them; on hardware the same bytes come from a serial port or UDP and
``lumenpose publish-device --source serial:/dev/ttyACM0`` does what ``DevicePipeline`` does
below, publishing the records on zenoh instead of returning them.
"""

from __future__ import annotations

import argparse

import numpy as np

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.evaluation import ate
from lumenpose.sensors.records import ImuSample
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.transport import codec
from lumenpose.transport.device import (
    CcdFrontEnd,
    DevicePipeline,
    PsdFrontEnd,
    encode_frame,
    simulated_frames,
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sensor", choices=("ccd", "psd"), default="ccd")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--out", help="also write the byte stream here (for publish-device)")
    args = ap.parse_args(argv)

    sc = simulate(preset("walk", args.sensor, args.duration), seed=1)
    stream = b"".join(frame for _, frame in simulated_frames(sc, seed=2))
    # one frame by hand: what firmware writes for one IMU sample
    one = encode_frame(codec.encode(ImuSample(0.001, np.zeros(3), np.array([0, 0, 9.81]))))
    print(f"one IMU frame: {len(one)} bytes: {one[:8].hex(' ')} ... (sync, length, message, CRC)")
    print(f"{len(stream) / 1e6:.1f} MB of frames for {args.duration:g} s of {args.sensor}")
    if args.out:
        with open(args.out, "wb") as f:
            f.write(stream)
        print(f"wrote {args.out}: lumenpose publish-device --source file:{args.out}")

    fe = (
        CcdFrontEnd(sc.ccd_sensor)
        if args.sensor == "ccd"
        else PsdFrontEnd(sc.layout, sc.psd_camera)
    )
    pipe = DevicePipeline(fe)
    records = []
    for i in range(0, len(stream), 4096):  # whatever chunks the port delivers
        records += [r for kind, r, _ in pipe.feed(stream[i : i + 4096]) if "/" not in kind]
    records += [r for _, r, _ in pipe.flush()]
    c = pipe.counters
    print(f"front-end: {c.imu} IMU, {c.ccd} CCD detections, {c.psd} PSD observations, "
          f"{pipe.reader.crc_errors} CRC errors, {c.refused} refused")  # fmt: skip

    ekf = EkfEstimator(FusionConfig.from_scenario(sc))
    acc = ate(ekf.run(records), sc.truth_at, 1.5)
    print(f"EKF on the device's records: {acc.pos_rmse_m * 1e3:.3f} mm position RMSE")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
