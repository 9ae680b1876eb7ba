"""The simulated sensor publisher (``lumenpose simulate``) and the publishers every
sensor agent declares (the device publishers use them too)."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from lumenpose.sensors import registry
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.frames import quat_wxyz
from lumenpose.sensors.scenario import PsdSchedule, preset, simulate

from . import codec
from .anchors import MAX_TIME_OFFSET_S, map_doc, new_session
from .session import reliable_publisher, session_from_args, stop_event
from .topics import key

_ZERO6 = np.zeros((6, 6))


def agent_publishers(
    session, prefix: str, agent: str, anchors, extra: dict[str, int] | None = None
) -> dict:
    """A sensor agent's publishers (``imu``, one per sensor kind, ``anchors`` and the
    ``extra`` keys with their message types), and its anchor map served as a queryable:
    ``anchors`` is the map's payload, or a function giving the current one (a new
    session's)."""
    kinds = {"imu": codec.IMU, **{k.name: k.wire_id for k in registry.kinds()},
             "anchors": codec.ANCHORS, **(extra or {})}  # fmt: skip
    pubs = {k: reliable_publisher(session, key(prefix, agent, k), t) for k, t in kinds.items()}
    k_map = key(prefix, agent, "anchors")
    current = anchors if callable(anchors) else lambda: anchors
    session.declare_queryable(k_map, lambda q: q.reply(k_map, current()))
    return pubs


def key_of(record) -> str:
    """The key suffix a record travels on: ``imu`` or its sensor kind's name."""
    kind = registry.of_record(record)
    return kind.name if kind is not None else "imu"


def mounting_from_args(args) -> tuple[np.ndarray, np.ndarray]:
    """``(body_R_sensor, body_t_sensor_m)`` from ``--body-rpy-sensor-deg`` (fixed-axis
    x, y, z, as URDF's rpy) and ``--body-t-sensor``; identity where not given."""
    from scipy.spatial.transform import Rotation

    rpy = getattr(args, "body_rpy_sensor_deg", None) or (0.0, 0.0, 0.0)
    t = getattr(args, "body_t_sensor", None) or (0.0, 0.0, 0.0)
    return Rotation.from_euler("xyz", rpy, degrees=True).as_matrix(), np.array(t, dtype=float)


def time_offset_from_args(args) -> dict:
    """``map_doc``'s time-offset arguments from ``--time-offset-ms`` and
    ``--estimate-time-offset``."""
    ms = getattr(args, "time_offset_ms", 0.0) or 0.0
    if abs(ms) > 1e3 * MAX_TIME_OFFSET_S:
        raise InputError(f"--time-offset-ms: {ms:g} ms is beyond {1e3 * MAX_TIME_OFFSET_S:g} ms")
    return {
        "time_offset_s": ms * 1e-3,
        "estimate_time_offset": bool(getattr(args, "estimate_time_offset", False)),
    }


def scenario_from_args(args):
    kw = {"psd": PsdSchedule(mode=args.psd_mode)} if args.sensor == "psd" else {}
    R, t = mounting_from_args(args)
    cfg = preset(
        args.scenario, args.sensor, args.duration, body_R_sensor=R, body_t_sensor_m=t, **kw
    )
    others = getattr(args, "with_sensor", None) or ()
    if others:  # the room about the trajectory's start
        specs = registry.default_specs(others, cfg.trajectory.state(0.0).p_m)
        cfg = replace(cfg, sensors=specs)
    return simulate(cfg, args.seed)


def scenario_map(sc, session: str, **time_offset) -> dict:
    """The anchor map of a simulated agent: its layout, sensor model and mounting, IMU;
    ``time_offset``: :func:`time_offset_from_args`'s."""
    c = sc.config
    model = {"ccd": sc.ccd_sensor, "psd": sc.psd_camera}.get(c.sensor)
    return map_doc(sc.layout, c.sensor, c.imu, c.imu_semantics, session, model,
                   c.body_R_sensor, c.body_t_sensor_m, **time_offset,
                   lighthouse=sc.lighthouse, sensors=c.sensors)  # fmt: skip


def paced(records, speed: float, stop, start_s: float | None = None):
    """``records`` from ``start_s`` on (None: from the first), each when its time comes at
    ``speed`` x real time counted from ``start_s`` (0: at once); stops when ``stop`` is set."""
    t0 = time.monotonic()
    for r in records:
        if stop.is_set():
            return
        if start_s is None:
            start_s = r.t_s
        if r.t_s < start_s:
            continue
        wait = t0 + (r.t_s - start_s) / speed - time.monotonic() if speed > 0 else 0.0
        if wait > 0:
            time.sleep(wait)
        yield r


def run_simulated_publisher(args) -> int:
    """Publish a simulated agent's records in (scaled) real time; serve its anchor map."""
    stop = stop_event()
    sc = scenario_from_args(args)
    doc = scenario_map(sc, new_session(), **time_offset_from_args(args))
    anchors_payload = codec.encode_json(codec.ANCHORS, doc)
    with session_from_args(args) as s:
        pubs = agent_publishers(s, args.prefix, args.agent, anchors_payload, {"truth": codec.POSE})
        time.sleep(args.startup_s)  # let subscribers discover us
        pubs["anchors"].put(anchors_payload)
        next_truth, next_map = 0.0, 1.0
        batcher = codec.ImuBatcher(getattr(args, "imu_batch", 1))
        for r in paced(sc.records, args.speed, stop, args.start_s):
            for m in batcher.add(r):
                pubs[key_of(m)].put(codec.encode(m))
            if r.t_s >= next_truth:
                st = sc.trajectory.state(r.t_s)
                truth = codec.PoseMsg(r.t_s, st.p_m, quat_wxyz(st.R), st.v_m_s, _ZERO6, codec.TRUTH)
                pubs["truth"].put(codec.encode(truth))
                next_truth += 0.01
            if r.t_s >= next_map:
                pubs["anchors"].put(anchors_payload)
                next_map += 1.0
        for m in batcher.flush():
            pubs["imu"].put(codec.encode(m))
        time.sleep(0.2)
    return 0
