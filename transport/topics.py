"""Key expressions: everything under one prefix, per agent.

    <prefix>/<agent>/imu | ccd | psd | raw/ccd | raw/psd   sensor records (publishers)
    <prefix>/<agent>/pose                                  EKF pose at IMU rate (fusion node)
    <prefix>/<agent>/pose/smoothed                         fixed-lag smoother's pose
    <prefix>/<agent>/status                                node status, once a second (JSON)
    <prefix>/<agent>/truth                                 ground truth (simulated agents only)
    <prefix>/<agent>/anchors                               anchor map (queryable)
    <prefix>/<agent>/device/status                         device publisher counters (JSON, 1 Hz)

The default prefix is ``lumenpose``; tests use a unique prefix each, so that runs on one
machine (zenoh scouts peers by multicast on loopback) never see each other's topics.
"""

from __future__ import annotations

DEFAULT_PREFIX = "lumenpose"
SENSOR_KINDS = ("imu", "ccd", "psd", "raw/ccd", "raw/psd")


def key(prefix: str, agent: str, kind: str) -> str:
    if not agent or "/" in agent or "*" in agent:
        raise ValueError(f"agent name must be a non-empty word without '/' or '*': {agent!r}")
    return f"{prefix}/{agent}/{kind}"


def agent_of(prefix: str, key_expr: str) -> tuple[str, str]:
    """``(agent, kind)`` of a key expression under ``prefix``."""
    rest = str(key_expr)[len(prefix) + 1 :]
    agent, _, kind = rest.partition("/")
    return agent, kind
