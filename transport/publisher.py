"""The simulated sensor publisher (``lumenpose simulate``) and the publishers every
sensor agent declares (the device publishers use them too)."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors import registry
from lumenpose.sensors.frames import quat_wxyz
from lumenpose.sensors.scenario import PsdSchedule, preset, simulate

from . import codec
from .anchors import map_doc, mounting_from_doc, new_session
from .configfile import flag_changes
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


def scenario_from_args(args):
    """The simulated agent of ``simulate`` / ``device-frames``: the preset, its main
    sensor mounted as ``--body-t-sensor`` / ``--body-rpy-sensor-deg`` say, and a sensor of
    each ``--with-sensor`` kind about the trajectory's start."""
    kw = {"psd": PsdSchedule(mode=args.psd_mode)} if args.sensor == "psd" else {}
    m = mounting_from_doc(flag_changes(vars(args)).get("body_T_sensor"))
    cfg = preset(
        args.scenario, args.sensor, args.duration, body_R_sensor=m.R, body_t_sensor_m=m.t_m,
        **kw,
    )  # fmt: skip
    others = getattr(args, "with_sensor", None) or ()
    if others:  # the room about the trajectory's start
        cfg = replace(cfg, sensors=registry.default_setups(others, cfg.trajectory.state(0.0).p_m))
    return simulate(cfg, args.seed)


def scenario_map(sc, session: str, **clock) -> dict:
    """The anchor map of a simulated agent: its anchors, sensors as installed, IMU;
    ``clock``: its main sensor's stated ``time_offset_s`` / ``estimate_time_offset``."""
    cfg = FusionConfig.from_scenario(sc)
    if clock:
        cfg = cfg.with_sensor(sc.config.sensor, **clock)
    return map_doc(cfg, session)


def clock_from_args(args) -> dict:
    """The main sensor's ``time_offset_s`` / ``estimate_time_offset`` from
    ``--time-offset-ms`` and ``--estimate-time-offset`` (what is given)."""
    ch = flag_changes(vars(args))
    return {k: ch[k] for k in ("time_offset_s", "estimate_time_offset") if k in ch}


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
    doc = scenario_map(sc, new_session(), **clock_from_args(args))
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
