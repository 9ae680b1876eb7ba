"""Key expressions: everything under one prefix, per agent.

    <prefix>/<agent>/imu | ccd | psd | raw/ccd | raw/psd   sensor records (publishers)
    <prefix>/<agent>/pose                                  EKF pose at IMU rate (fusion node)
    <prefix>/<agent>/pose/smoothed                         fixed-lag smoother's pose
    <prefix>/<agent>/status                                node status, once a second (JSON)
    <prefix>/<agent>/truth                                 ground truth (simulated agents only)
    <prefix>/<agent>/anchors                               anchor map (queryable)
    <prefix>/<agent>/device/status                         device publisher counters (JSON, 1 Hz)
    <prefix>/_node/<role>/<pid>                            liveliness token of a running node
                                                           (``fuse``, ``record``), once ready

The default prefix is ``lumenpose``; tests use a unique prefix each, so that runs on one
machine (zenoh scouts peers by multicast on loopback) never see each other's topics.
"""

from __future__ import annotations

DEFAULT_PREFIX = "lumenpose"
SENSOR_KINDS = ("imu", "ccd", "psd", "raw/ccd", "raw/psd")
RECORD_KINDS = ("imu", "ccd", "psd")  # the keys whose records the fusion node fuses


def key(prefix: str, agent: str, kind: str) -> str:
    if not agent or "/" in agent or "*" in agent:
        raise ValueError(f"agent name must be a non-empty word without '/' or '*': {agent!r}")
    return f"{prefix}/{agent}/{kind}"


def agent_of(prefix: str, key_expr: str) -> tuple[str, str]:
    """``(agent, kind)`` of a key expression under ``prefix``."""
    rest = str(key_expr)[len(prefix) + 1 :]
    agent, _, kind = rest.partition("/")
    return agent, kind


def node_key(prefix: str, role: str, ident: int | str) -> str:
    """The liveliness token a node declares once it is ready to take records."""
    return f"{prefix}/_node/{role}/{ident}"
