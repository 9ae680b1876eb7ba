"""Zenoh sessions: the embedded default and the flags every process takes.

Embedded default (no flags): a peer session that finds its peers by multicast scouting on
the local machine - zero configuration, no router. ``--connect`` / ``--listen`` endpoints
(e.g. ``tcp/127.0.0.1:7447``) and ``--mode peer|client|router`` for several machines; tests
use explicit loopback endpoints with multicast scouting off.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading
from collections import Counter

import zenoh

from .topics import node_key


def add_session_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--mode", choices=("peer", "client", "router"), default="peer")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    ap.add_argument(
        "--no-multicast",
        action="store_true",
        help="disable multicast scouting (use explicit endpoints)",
    )
    ap.add_argument("--prefix", default="lumenpose", help="key-expression prefix")


def make_config(mode: str = "peer", connect=(), listen=(), multicast: bool = True) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if not multicast:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def config_from_args(args) -> zenoh.Config:
    return make_config(args.mode, args.connect, args.listen, not args.no_multicast)


def stop_event() -> threading.Event:
    """An event set by SIGINT/SIGTERM, so a node leaves its loop and closes its session
    (a process exiting with a live subscriber and no ``close()`` hangs - DESIGN.md)."""
    ev = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
        ev.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return ev


def octet(schema: str) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(schema)


def reliable_publisher(session, key_expr: str, msg_type: int):
    """A publisher of one lumenpose message type: reliable, and blocking rather than
    dropping under congestion (DESIGN.md: ``DROP`` lost up to half the messages)."""
    from .codec import encoding_schema

    return session.declare_publisher(
        key_expr,
        encoding=octet(encoding_schema(msg_type)),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def announce_ready(session, prefix: str, role: str):
    """Declare this process's liveliness token (:func:`topics.node_key`): it is ready.
    Keep the returned token alive as long as the node runs."""
    return session.liveliness().declare_token(node_key(prefix, role, os.getpid()))


def wait_for_nodes(session, prefix: str, roles: dict[str, int], timeout_s: float) -> bool:
    """Block until ``roles[r]`` nodes of each role ``r`` have announced themselves ready
    (:func:`announce_ready`), or ``timeout_s`` passed; True if they all did."""
    alive: set[str] = set()
    lock, ready = threading.Lock(), threading.Event()

    def on_token(sample) -> None:  # zenoh thread
        k = str(sample.key_expr)
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(k)
            else:
                alive.discard(k)
            n = Counter(a.split("/")[-2] for a in alive)
            if all(n[r] >= want for r, want in roles.items()):
                ready.set()

    tokens = node_key(prefix, "*", "*")
    sub = session.liveliness().declare_subscriber(tokens, on_token, history=True)
    try:
        return ready.wait(timeout_s)
    finally:
        sub.undeclare()
