"""The recorder (``lumenpose record``: every payload under a prefix into an MCAP log) and
the replay (``lumenpose replay``: a log published again at any speed)."""

from __future__ import annotations

import json
import queue
import sys
import time

import zenoh

from .logs import McapLogWriter, log_prefix, read_log
from .progress import progress
from .session import announce_ready, session_from_args, stop_event


def run_recorder(args) -> int:
    stop = stop_event()
    q: queue.SimpleQueue = queue.SimpleQueue()
    with session_from_args(args) as s, McapLogWriter(args.out) as w:
        s.declare_subscriber(
            f"{args.prefix}/**",
            lambda smp: q.put((str(smp.key_expr), smp.payload.to_bytes(), time.time_ns())),
        )
        token = announce_ready(s, args.prefix, "record")  # noqa: F841 - alive while we run
        deadline = time.monotonic() + args.max_s if args.max_s else None
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            try:
                k, payload, t_ns = q.get(timeout=0.1)
            except queue.Empty:
                w.maybe_flush()
                continue
            w.write(k, payload, t_ns)
            w.maybe_flush()
        while not q.empty():
            w.write(*q.get())
    return 0


def run_replay(args) -> int:
    stop = stop_event()
    msgs = read_log(args.log)
    src = log_prefix(msgs, args.prefix_from or None)
    dst = args.prefix or src
    if msgs.truncated:
        print(
            f"{args.log}: truncated, {msgs.bytes_lost} bytes lost after {len(msgs)} messages",
            file=sys.stderr,
        )
    n = 0
    with session_from_args(args) as s:
        pubs = {}
        time.sleep(args.startup_s)
        t0_log = msgs[0][2] if msgs else 0
        t0 = time.monotonic()
        for k, payload, t_ns in progress(msgs, desc="replay", unit="msg"):
            if stop.is_set():
                break
            if not k.startswith(src + "/"):
                continue
            k = dst + k[len(src) :]
            wait = t0 + (t_ns - t0_log) * 1e-9 / args.speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            if k not in pubs:
                pubs[k] = s.declare_publisher(
                    k,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
            pubs[k].put(payload)
            n += 1
        time.sleep(0.2)
    print(json.dumps({"replayed": n, "prefix": dst, **msgs.summary()}), file=sys.stderr)
    return 0
