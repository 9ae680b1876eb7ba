"""Zenoh sessions: the embedded default and the flags every process takes.

Secure by default: with no flags a process opens a peer session on loopback only, with no
multicast scouting. The processes of one machine meet at one rendezvous endpoint,
``tcp/127.0.0.1:7447`` (:data:`RENDEZVOUS`): the first to start listens there, and the
others connect to it. Each one also listens on a loopback port of its own, so that zenoh's
gossip links them directly and they keep talking when the first one exits. A
``lumenpose router`` on that endpoint takes the first process's place.

For several machines, use ``--connect`` / ``--listen`` endpoints (e.g. ``tcp/10.0.0.2:7447``,
``tls/...``), ``--mode client|router``, or ``--discover`` for zenoh's own default: multicast
scouting, and listening on every interface. ``--zenoh-config FILE`` (zenoh's JSON5) is the
base for anything else (TLS, mTLS, user/password, ``access_control``). Flags on the command
line override it, and these defaults fill in only what neither of them sets.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import threading
import time
from collections import Counter

import zenoh

from lumenpose.sensors.errors import InputError

from .topics import node_key

LOOPBACK = "127.0.0.1"
RENDEZVOUS = f"tcp/{LOOPBACK}:7447"  # the embedded default's meeting point (zenoh's port)
OWN_PORT = f"tcp/{LOOPBACK}:0"  # a loopback port of the process's own (gossip links)


def add_session_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--mode", choices=("peer", "client", "router"), default=None)
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    ap.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="default: loopback only (tcp/0.0.0.0:7447 or tls/... for other machines)",
    )
    ap.add_argument(
        "--discover",
        action="store_true",
        help="scout for peers by multicast and listen on every interface (zenoh's default)",
    )
    ap.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="zenoh JSON5 configuration (TLS, mTLS, user/password, access_control); "
        "flags override it",
    )
    ap.add_argument("--prefix", default="lumenpose", help="key-expression prefix")


def zenoh_message(exc: Exception) -> str:
    """A zenoh error's message without the Rust source locations it carries."""
    return re.sub(r" at /\S+:\d+\.", "", str(exc))


def _set(conf: zenoh.Config, key: str, value) -> None:
    conf.insert_json5(key, json.dumps(value))


def session_configs(
    mode: str | None = None,
    connect=(),
    listen=(),
    discover: bool = False,
    zenoh_config: str | None = None,
) -> list[zenoh.Config]:
    """The configurations :func:`open_session` tries, in order: one, or for the embedded
    default two (listen at :data:`RENDEZVOUS`; else connect to it).

    Raises :class:`InputError` naming the file if ``zenoh_config`` cannot be read."""

    def base() -> zenoh.Config:
        if zenoh_config is None:
            return zenoh.Config()
        try:
            return zenoh.Config.from_file(zenoh_config)
        except Exception as exc:  # zenoh.ZError, or the file missing
            raise InputError(
                f"{zenoh_config}: not a zenoh configuration: {zenoh_message(exc)}"
            ) from None

    conf = base()
    mode = mode or json.loads(conf.get_json("mode")) or "peer"
    _set(conf, "mode", mode)
    if connect:
        _set(conf, "connect/endpoints", list(connect))
    if listen:
        _set(conf, "listen/endpoints", list(listen))
    if discover:
        _set(conf, "scouting/multicast/enabled", True)
        return [conf]
    if json.loads(conf.get_json("scouting/multicast/enabled")) is None:
        _set(conf, "scouting/multicast/enabled", False)
    has_connect = bool(json.loads(conf.get_json("connect/endpoints")))
    has_listen = conf.get_json("listen/endpoints") != zenoh.Config().get_json("listen/endpoints")
    if mode == "client":
        if not has_connect:
            _set(conf, "connect/endpoints", [RENDEZVOUS])
        return [conf]
    if mode == "router" or has_connect or has_listen:
        if not has_listen:
            _set(conf, "listen/endpoints", [RENDEZVOUS if mode == "router" else OWN_PORT])
        return [conf]
    _set(conf, "listen/endpoints", [RENDEZVOUS])
    joiner = base()  # the same file, connecting to the rendezvous instead
    _set(joiner, "mode", mode)
    _set(joiner, "listen/endpoints", [OWN_PORT])
    _set(joiner, "scouting/multicast/enabled", False)
    _set(joiner, "connect/endpoints", [RENDEZVOUS])
    _set(joiner, "connect/timeout_ms", 0)  # open now; the link comes up in the background
    _set(joiner, "connect/exit_on_failure", False)
    return [conf, joiner]


def open_session(
    mode: str | None = None,
    connect=(),
    listen=(),
    discover: bool = False,
    zenoh_config: str | None = None,
) -> zenoh.Session:
    """A zenoh session on these flags (:func:`session_configs`; the module's docstring)."""
    *first, last = session_configs(mode, connect, listen, discover, zenoh_config)
    for conf in first:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:  # the rendezvous is taken: some process listens there
            pass
    return zenoh.open(last)


def session_from_args(args) -> zenoh.Session:
    return open_session(args.mode, args.connect, args.listen, args.discover, args.zenoh_config)


def session_flags(args) -> list[str]:
    """The session flags of ``args`` as a command line, for a child process."""
    out = ["--prefix", args.prefix]
    if args.mode:
        out += ["--mode", args.mode]
    for flag, values in (("--connect", args.connect), ("--listen", args.listen)):
        for v in values:
            out += [flag, v]
    if args.discover:
        out.append("--discover")
    if args.zenoh_config:
        out += ["--zenoh-config", args.zenoh_config]
    return out


def stop_event() -> threading.Event:
    """An event set by SIGINT/SIGTERM, so a node leaves its loop and closes its session
    (a process exiting with a live subscriber and no ``close()`` hangs - docs/design.md)."""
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
    dropping under congestion (docs/design.md: ``DROP`` lost up to half the messages)."""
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


def wait_for_nodes(
    session, prefix: str, roles: dict[str, int], timeout_s: float, stop=None
) -> bool:
    """Block until ``roles[r]`` nodes of each role ``r`` have announced themselves ready
    (:func:`announce_ready`), or ``timeout_s`` passed, or the event ``stop`` is set; True
    if they all did."""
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
    t_end = time.monotonic() + timeout_s
    try:
        while not ready.wait(0.1):
            if time.monotonic() > t_end or (stop is not None and stop.is_set()):
                return False
        return True
    finally:
        sub.undeclare()
