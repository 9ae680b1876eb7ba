"""The fusion node (``lumenpose fuse``): one estimator per agent, fed from the network.

zenoh callbacks only put payloads on a queue; the node's loop decodes them, puts each
agent's records in time order (a :class:`~lumenpose.fusion.ordering.ReorderWindow` of
``reorder_s`` record time: zenoh delivers each key in order but interleaves the keys) and
hands them to the agent's estimator. ``estimator="ekf"``: a pose per IMU sample on
``<agent>/pose`` (the EKF's state at that sample, :meth:`EkfEstimator.predict_now`);
``"fixed_lag"``: the fixed-lag smoother (its own process: GTSAM holds the GIL while it
optimises), the newest state on ``<agent>/pose/smoothed``. Status once a second.
"""

from __future__ import annotations

import gc
import logging
import os
import pickle
import queue
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import zenoh

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.graph import FixedLagEstimator
from lumenpose.fusion.ordering import ReorderWindow
from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.frames import quat_wxyz
from lumenpose.sensors.records import CcdDetection, ImuSample, PsdObservation
from lumenpose.sensors.scenario import preset, simulate

from . import codec
from .anchors import config_from_doc
from .session import announce_ready, config_from_args, reliable_publisher, stop_event
from .topics import RECORD_KINDS, agent_of, key

log = logging.getLogger("lumenpose")

# The node's reorder window (record time), per estimator. The EKF re-fuses a later record
# at its own time, so its window only sets how often that happens. The fixed-lag smoother
# refuses a record older than what it has applied: on 2 cores, at a lower priority, its
# input arrives in bursts; it publishes a 1 s lag anyway.
EKF_REORDER_MS = 50.0
FIXED_LAG_REORDER_MS = 300.0
_ZERO6 = np.zeros((6, 6))
_PENDING_MAX = 20000  # records held per agent while its anchor map is unknown
#: what each key accepts: anything else on it is refused and counted, however well-formed
_ACCEPTS = {
    "imu": (ImuSample, codec.ImuBatch),
    "ccd": (CcdDetection,),
    "psd": (PsdObservation,),
}
MAX_LEAD_S = 10.0  # a record this far ahead of the agent's newest is refused (a bad clock)


def pose_msg(t_s: float, nav, P: np.ndarray, flags: int = 0) -> codec.PoseMsg:
    """The POSE message of a ``gtsam.NavState`` with the ``[omega, p]`` block of its
    covariance ``P`` (6x6 or larger)."""
    return codec.PoseMsg(
        t_s, nav.position(), quat_wxyz(nav.attitude().matrix()), nav.velocity(), P[:6, :6], flags
    )


@dataclass
class Agent:
    """One agent's state in the node: its estimator (once its anchor map is known), its
    reorder window, its publishers and its counters."""

    name: str
    window: ReorderWindow
    ekf: EkfEstimator | None = None  # the EKF, or the fixed-lag smoother's front end
    smoother: FixedLagEstimator | None = None
    pending: list = field(default_factory=list)  # records that came before the map
    map_asked_s: float = -np.inf
    last_pose_t_s: float = -np.inf
    received: int = 0  # valid sensor records received
    records: int = 0  # handed to the estimator
    refused_payloads: int = 0  # payloads that did not decode
    refused_records: int = 0  # records the estimator refused (late, unknown anchor, ...)
    estimator_failures: int = 0  # errors inside the estimator, or a non-finite state:
    # each restarts this agent's estimator (the others go on)
    newest_t_s: float = -np.inf  # the newest record time handed to the estimator
    rate_base: tuple | None = None  # (time, counts) at the last status
    pubs: dict = field(default_factory=dict)


class FusionNode:
    """One :class:`Agent` per agent name, fed from :attr:`q` by :meth:`step`.

    Diagnostics: with ``LUMENPOSE_DUMP_ORDER=path`` in the environment, ``lumenpose fuse``
    pickles every payload in the order it arrived when it exits, so a live run can be
    replayed offline exactly as the node saw it."""

    def __init__(
        self,
        session,
        prefix: str,
        agent: str = "*",
        map_timeout_s: float = 2.0,
        reorder_s: float | None = None,
        estimator: str = "ekf",
    ):
        if estimator not in ("ekf", "fixed_lag"):
            raise ValueError(f"estimator must be 'ekf' or 'fixed_lag', got {estimator!r}")
        self.s, self.prefix, self.estimator = session, prefix, estimator
        if reorder_s is None:  # the estimator's default (above)
            reorder_s = 1e-3 * (
                FIXED_LAG_REORDER_MS if estimator == "fixed_lag" else EKF_REORDER_MS
            )
        self.reorder_s = reorder_s
        self.map_timeout_s = map_timeout_s
        self.agents: dict[str, Agent] = {}
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.latency: deque[float] = deque(maxlen=5000)  # the status's window
        self.received: list | None = [] if os.environ.get("LUMENPOSE_DUMP_ORDER") else None
        self._out: list = []  # (agent, PoseMsg, t_rx) made while handling one message
        self._subs = [
            session.declare_subscriber(f"{prefix}/{agent}/{k}", self._on_sample)
            for k in (*RECORD_KINDS, "anchors")
        ]

    def _on_sample(self, sample) -> None:  # zenoh thread: no work here
        self.q.put((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

    def _agent(self, name: str) -> Agent:
        a = self.agents.get(name)
        if a is None:
            a = self.agents[name] = Agent(name, ReorderWindow(self.reorder_s))
        return a

    def _pub(self, a: Agent, kind: str, msg_type: int):
        p = a.pubs.get(kind)
        if p is None:
            p = a.pubs[kind] = reliable_publisher(self.s, key(self.prefix, a.name, kind), msg_type)
        return p

    # -- the loop --------------------------------------------------------------------------
    def step(self, timeout_s: float = 0.05) -> bool:
        """Handle one queued payload (waiting up to ``timeout_s``); False if there was none."""
        try:
            k, payload, t_rx = self.q.get(timeout=timeout_s)
        except queue.Empty:
            return False
        name, kind = agent_of(self.prefix, k)
        a = self._agent(name)
        if self.received is not None:
            self.received.append((k, payload))
        try:
            msg = codec.decode(payload)
            if kind == "anchors" and codec.peek_type(payload) != codec.ANCHORS:
                raise codec.DecodeError("anchors: not an ANCHORS message")
            if kind != "anchors" and not isinstance(msg, _ACCEPTS[kind]):
                raise codec.DecodeError(f"{kind}: a {type(msg).__name__} is not accepted here")
        except codec.DecodeError as exc:
            a.refused_payloads += 1
            log.warning("refused payload on %s: %s", k, exc)
            return True
        if kind == "anchors":
            if a.ekf is None:
                try:
                    cfg = config_from_doc(msg)
                    self._start(a, cfg)
                except codec.DecodeError as exc:
                    a.refused_payloads += 1
                    log.warning("refused anchor map on %s: %s", k, exc)
                except Exception as exc:  # noqa: BLE001 - a map no estimator can take
                    a.refused_payloads += 1
                    a.ekf = a.smoother = None
                    log.warning("refused anchor map on %s: %s: %s", k, type(exc).__name__, exc)
            return True
        items = msg.samples if isinstance(msg, codec.ImuBatch) else (msg,)
        ahead = a.newest_t_s + MAX_LEAD_S if a.newest_t_s > -np.inf else np.inf
        n_ahead = sum(r.t_s > ahead for r in items)
        if n_ahead:
            a.refused_records += n_ahead
            log.warning("agent %s: %d record(s) over %g s ahead refused", name, n_ahead, MAX_LEAD_S)
            items = [r for r in items if r.t_s <= ahead]
        a.received += len(items)
        if a.ekf is None:
            a.pending.extend(items)
            del a.pending[:-_PENDING_MAX]  # bounded while no map is known
            self._query_map(a)
            return True
        for r in items:
            for due, t in a.window.push(r, t_rx):
                self._fuse(a, due, t)
        self._publish_poses(batch=len(items) > 1)
        return True

    def flush(self) -> None:
        """Fuse every record still waiting in a reorder window."""
        for a in self.agents.values():
            for r, t_rx in a.window.flush():
                self._fuse(a, r, t_rx)
        self._publish_poses(batch=False)

    def _query_map(self, a: Agent) -> None:
        """Ask for the agent's anchor map without waiting: the reply comes back through the
        queue as an ``anchors`` payload (asked again every ``map_timeout_s`` until it does)."""
        now = time.monotonic()
        if now - a.map_asked_s < self.map_timeout_s:
            return
        a.map_asked_s = now
        k = key(self.prefix, a.name, "anchors")

        def on_reply(reply, k=k) -> None:  # zenoh thread: no work here
            if reply.ok is not None:
                self.q.put((k, reply.ok.payload.to_bytes(), time.monotonic()))

        self.s.get(k, on_reply, timeout=self.map_timeout_s)

    def _start(self, a: Agent, cfg: FusionConfig) -> None:
        if self.estimator == "fixed_lag":
            # the node's window already puts records in time order: a second one inside
            # the smoother would only delay its poses
            a.smoother = FixedLagEstimator(replace(cfg, reorder_s=0.0), record_online=True)
            a.ekf = a.smoother.ekf
        else:
            a.ekf = EkfEstimator(cfg)
        # the first status's rates run from here (records that waited for the map included)
        a.rate_base = (time.monotonic(), (0, 0, 0))
        log.info(
            "agent %s: anchor map with %d anchors, %s started",
            a.name,
            len(cfg.layout),
            self.estimator,
        )
        pending, a.pending = a.pending, []
        for r in pending:
            for due, t in a.window.push(r, None):
                self._fuse(a, due, t)
        self._publish_poses(batch=False)

    def _fuse(self, a: Agent, record, t_rx) -> None:
        a.records += 1
        a.newest_t_s = max(a.newest_t_s, record.t_s)
        try:
            if a.smoother is not None:
                self._fuse_smoother(a, record)
                return
            a.ekf.process(record)
            if type(record) is not ImuSample or not a.ekf.initialized:
                return
            # the pose is the EKF's newest state, stamped with its own time: after a late
            # sample (re-fused by a replay) that is a newer epoch's, not the sample's; a
            # pose is published only when that time moves on
            t_now = a.ekf.t_now_s
            if t_now > a.last_pose_t_s:
                pose = pose_msg(t_now, a.ekf.predict_now(), a.ekf.P)
                if not (np.isfinite(pose.p_m).all() and np.isfinite(pose.cov).all()):
                    raise FloatingPointError("the state is not finite")
                a.last_pose_t_s = t_now
                self._out.append((a, pose, t_rx))
        except LumenposeError as exc:
            a.refused_records += 1
            log.info("agent %s: record refused: %s", a.name, exc)
        except Exception as exc:  # noqa: BLE001 - one agent's failure is not the node's
            a.estimator_failures += 1
            log.warning(
                "agent %s: estimator failed (%s: %s), restarted", a.name, type(exc).__name__, exc
            )
            self._restart_agent(a)

    def _restart_agent(self, a: Agent) -> None:
        """A fresh estimator for ``a`` on its configuration: the start-up graph again."""
        cfg = a.ekf.config
        if a.smoother is not None:
            a.smoother = FixedLagEstimator(cfg, record_online=True)
            a.ekf = a.smoother.ekf
        else:
            a.ekf = EkfEstimator(cfg)

    def _fuse_smoother(self, a: Agent, record) -> None:
        """The fixed-lag smoother: the newest state's estimate on ``pose/smoothed``."""
        sm = a.smoother
        n_before = len(sm.online)
        try:
            sm.process(record)
        except RuntimeError as exc:  # GTSAM's: the smoother restarts from its EKF
            a.refused_records += 1
            log.warning("agent %s: smoother failed on a record: %s", a.name, exc)
            return
        o = sm.online
        for k in range(n_before, len(o)):
            smoothed = codec.PoseMsg(o.t_s[k], o.p_m[k], quat_wxyz(o.R[k]), np.zeros(3), _ZERO6, 1)
            self._pub(a, "pose/smoothed", codec.POSE).put(codec.encode(smoothed))

    def _publish_poses(self, batch: bool) -> None:
        """The poses made while handling one message: one POSEBATCH per agent if that
        message was an IMU batch, else one POSE each."""
        if not self._out:  # most optical records make no pose
            return
        out, self._out = self._out, []
        by_agent: dict[str, tuple[Agent, list]] = {}
        for a, pose, t_rx in out:
            if batch:
                by_agent.setdefault(a.name, (a, []))[1].append(pose)
            else:
                self._pub(a, "pose", codec.POSE).put(codec.encode(pose))
            if t_rx is not None:
                self.latency.append(time.monotonic() - t_rx)
        for a, poses in by_agent.values():
            msg = codec.PoseBatch(tuple(poses)) if len(poses) > 1 else poses[0]
            self._pub(a, "pose", codec.POSE).put(codec.encode(msg))

    # -- status ----------------------------------------------------------------------------
    def status(self, a: Agent, now: float, latency_ms: dict) -> dict:
        """The agent's status document (and the rates since the last one); ``latency_ms``:
        the node's latency statistics (:meth:`_latency_ms`), the same for every agent."""
        c = a.ekf.counters
        counts = (a.received, c.imu, c.ccd + c.psd)  # rates: received, IMU, optical
        t_prev, prev = a.rate_base or (now, counts)
        dt = now - t_prev
        rates = [(x - y) / dt if dt > 0 else None for x, y in zip(counts, prev, strict=True)]
        a.rate_base = (now, counts)
        traj = a.ekf.trajectory()
        doc = {
            "agent": a.name,
            "records": a.records,
            "received": a.received,
            "refused_payloads": a.refused_payloads,
            "refused_records": a.refused_records,
            "estimator_failures": a.estimator_failures,
            "imu_out_of_range": c.out_of_range,
            "imu": c.imu,
            "ccd": c.ccd,
            "psd": c.psd,
            "readings_fused": c.readings_fused,
            "gate_rejects": c.gate_rejects,
            "replays": c.replays,
            "resets": c.resets,
            "late_refused": c.late_refused,
            "initialized": a.ekf.initialized,
            **latency_ms,
            "t_s": traj.t_s[-1] if len(traj) else None,
            "received_per_s": rates[0],
            "imu_per_s": rates[1],
            "optical_per_s": rates[2],
            "estimator": self.estimator,
        }
        if a.smoother is not None:
            doc["smoother_resets"] = a.smoother.resets
            doc["smoothed_states"] = len(a.smoother.online)
        return doc

    def _latency_ms(self) -> dict:
        lat = np.array(self.latency) * 1e3
        return {
            "latency_ms_median": float(np.median(lat)) if lat.size else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
        }

    def publish_status(self) -> None:
        now, latency_ms = time.monotonic(), self._latency_ms()  # once, not per agent
        for a in self.agents.values():
            if a.ekf is None:
                continue
            kind = "status" if a.smoother is None else "status/smoothed"
            doc = self.status(a, now, latency_ms)
            self._pub(a, kind, codec.STATUS).put(codec.encode_json(codec.STATUS, doc))


def warm_up_estimators() -> float:
    """Run the EKF briefly on a simulated CCD and PSD hover, fed as the node feeds it, so
    that its compiled kernels are loaded (or, on a fresh install, compiled: seconds) before
    the first record arrives instead of stalling it. Returns the seconds it took."""
    t0 = time.perf_counter()
    for sensor in ("ccd", "psd"):
        sc = simulate(preset("hover", sensor, 0.5), 0)
        ekf = EkfEstimator(FusionConfig.from_scenario(sc))
        ekf.run(codec.decode(codec.encode(r)) for r in sc.records)
        pose_msg(ekf.t_now_s, ekf.predict_now(), ekf.P)
    return time.perf_counter() - t0


def run_fusion_node(args) -> int:
    stop = stop_event()
    if getattr(args, "nice", 0):  # >= 0: the parser's type
        os.nice(args.nice)
    log.info("estimator kernels ready in %.2f s", warm_up_estimators())
    # what is alive now (gtsam, numba, scipy: ~160 000 objects) lives as long as the node:
    # frozen, the collector's full passes skip it (each one a latency spike)
    gc.collect()
    gc.freeze()
    with zenoh.open(config_from_args(args)) as s:
        node = FusionNode(
            s,
            args.prefix,
            args.agent,
            reorder_s=None if args.reorder_ms is None else args.reorder_ms * 1e-3,
            estimator=getattr(args, "estimator", "ekf"),
        )
        token = announce_ready(s, args.prefix, "fuse")  # noqa: F841 - alive while we run
        next_status = time.monotonic() + 1.0
        deadline = time.monotonic() + args.max_s if args.max_s else None
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            node.step()
            budget = time.monotonic() + 0.05  # status stays on time under a backlog
            while not node.q.empty() and time.monotonic() < budget:  # no queue.Empty raised
                node.step(0.0)
            if time.monotonic() >= next_status:
                node.publish_status()
                next_status += 1.0
        node.flush()
        node.publish_status()
        if os.environ.get("LUMENPOSE_DUMP_ORDER"):
            with open(os.environ["LUMENPOSE_DUMP_ORDER"], "wb") as f:
                pickle.dump(node.received, f)
    return 0
