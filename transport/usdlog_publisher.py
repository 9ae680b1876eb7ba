"""``lumenpose publish-device --source usdlog:PATH``: a Crazyflie uSD log published as if
live."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lumenpose.fusion.crazyflie import log_config
from lumenpose.sensors.bitcraze import log_records
from lumenpose.sensors.errors import InputError
from lumenpose.sensors.lighthouse import load_system_config
from lumenpose.sensors.usdlog import read_usd_log


def run_log_publisher(args) -> int:
    """``lumenpose publish-device --source usdlog:PATH``: a Crazyflie uSD log published as
    if live, on the log's clock, at ``--speed`` (0: at once): its IMU on ``imu``, its
    sweeps on ``lighthouse``, a map with the stations of ``--system-config`` (default: the
    ``system-config.yaml`` beside the log), the IMU's noise as measured in the log and the
    time offset to be estimated; a JSON line of counts at the end."""
    import json
    import sys
    import time

    from . import codec
    from .anchors import agent_doc, map_doc, new_session
    from .configfile import from_args
    from .publisher import agent_publishers, key_of, paced
    from .session import announce_ready, session_from_args, stop_event

    path = Path(args.source.removeprefix("usdlog:"))
    try:
        log = read_usd_log(path)
        system = load_system_config(args.system_config or path.parent / "system-config.yaml")
    except InputError as exc:
        print(f"publish-device: {exc}", file=sys.stderr)
        return 2
    records = log_records(log)
    settings, config_flags, flags = from_args(args)  # the log's agent: a Lighthouse deck
    config_flags.pop("kind", None)
    flags.pop("kind", None)
    own = log_config(log, system)
    cfg = settings.config(agent_doc(own), config_flags, flags, own.tuning(), args.agent)
    doc = map_doc(cfg, new_session())
    anchors = codec.encode_json(codec.ANCHORS, doc)
    counts = {"imu": 0, "lighthouse": 0}
    stop = stop_event()
    t_end = time.monotonic() + args.max_s if args.max_s else np.inf
    with session_from_args(args) as s:
        pubs = agent_publishers(
            s, args.prefix, args.agent, anchors, {"device/status": codec.STATUS}
        )
        time.sleep(args.startup_s)
        pubs["anchors"].put(anchors)
        token = announce_ready(s, args.prefix, "device")  # noqa: F841 - publishing from now on
        next_map = time.monotonic() + 1.0
        for r in paced(records, args.speed, stop):
            kind = key_of(r)
            pubs[kind].put(codec.encode(r))
            counts[kind] += 1
            if time.monotonic() >= next_map:
                pubs["anchors"].put(anchors)
                next_map += 1.0
            if time.monotonic() >= t_end:
                break
        final = {"agent": args.agent, "source": args.source, "final": True, "published": counts,
                 "crc_ok": log.crc_ok, "truncated_at": log.truncated_at}  # fmt: skip
        pubs["device/status"].put(codec.encode_json(codec.STATUS, final))
        print(json.dumps(final), flush=True)
        time.sleep(0.2)
    return 0
