"""The do-nothing node (``lumenpose relay``), the latency baseline of
``benchmarks/transport.py``."""

from __future__ import annotations

import queue
import time

from . import codec
from .session import reliable_publisher, session_from_args, stop_event


def run_relay(args) -> int:
    """A do-nothing node (the latency baseline): every ``<agent>/imu`` sample is republished
    unchanged on ``<agent>/pose`` from the main loop, through the same queue as the node."""
    stop = stop_event()
    q: queue.SimpleQueue = queue.SimpleQueue()
    with session_from_args(args) as s:
        s.declare_subscriber(
            f"{args.prefix}/*/imu", lambda m: q.put((str(m.key_expr), m.payload.to_bytes()))
        )
        pubs = {}
        deadline = time.monotonic() + args.max_s if args.max_s else None
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            try:
                k, payload = q.get(timeout=0.05)
            except queue.Empty:
                continue
            out = k[: -len("imu")] + "pose"
            if out not in pubs:
                pubs[out] = reliable_publisher(s, out, codec.POSE)
            pubs[out].put(payload)
    return 0
