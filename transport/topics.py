"""Key expressions: everything under one prefix, per agent.

    <prefix>/<agent>/imu                                   IMU samples and batches
    <prefix>/<agent>/<kind>                                each sensor kind's records
                                                           (ccd, psd, lighthouse, uwb, ...:
                                                           lumenpose.sensors.registry)
    <prefix>/<agent>/raw/ccd | raw/psd                     raw sensor data
    <prefix>/<agent>/pose                                  EKF pose at IMU rate (fusion node)
    <prefix>/<agent>/pose/smoothed                         fixed-lag smoother's pose
    <prefix>/<agent>/status                                agent status, once a second (JSON)
    <prefix>/_node/fuse/<pid>/status                       the fusion node's own status
    <prefix>/<agent>/truth                                 ground truth (simulated agents only)
    <prefix>/<agent>/anchors                               anchor map (queryable)
    <prefix>/<agent>/device/status                         device publisher counters (JSON, 1 Hz)
    <prefix>/_node/<role>/<pid>                            liveliness token of a running node
                                                           (``fuse``, ``record``), once ready

The default prefix is ``lumenpose``; the demo and the tests use a unique prefix (and port)
each, so that runs on one machine never see each other's topics. Beside these, a log holds
standard channels (:mod:`.log_channels`) and ``--ros2`` puts rmw_zenoh keys
(:mod:`.ros2`).
"""

from __future__ import annotations

from lumenpose.sensors import registry

DEFAULT_PREFIX = "lumenpose"


def record_kinds() -> tuple[str, ...]:
    """The keys whose records the fusion node fuses: ``imu`` and every sensor kind's."""
    return ("imu", *registry.names())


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
