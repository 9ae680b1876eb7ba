"""The processes: simulated sensor publisher, fusion node, recorder, replay.

Each ``run_*`` takes parsed arguments, opens one zenoh session with ``with``, loops until
its work is done or SIGINT/SIGTERM, and returns an exit code. Heavy work never runs in a
zenoh callback: callbacks put payloads on a queue that the node's main loop drains.
"""

from __future__ import annotations

import gc
import heapq
import json
import logging
import os
import pickle
import queue
import sys
import time
from collections import defaultdict, deque
from dataclasses import replace

import numpy as np
import zenoh
from numba import njit
from scipy.spatial.transform import Rotation

from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator
from lumenpose.fusion.graph import FixedLagEstimator
from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.records import CcdDetection, ImuSample, PsdObservation
from lumenpose.sensors.scenario import PsdSchedule, preset, simulate

from . import codec
from .anchors import config_from_doc, map_doc
from .progress import progress
from .session import announce_ready, config_from_args, octet, stop_event
from .topics import agent_of, key

log = logging.getLogger("lumenpose")
_KIND = {
    ImuSample: ("imu", codec.IMU),
    CcdDetection: ("ccd", codec.CCD),
    PsdObservation: ("psd", codec.PSD),
}


def _publisher(session, k: str, msg_type: int):
    return session.declare_publisher(
        k,
        encoding=octet(codec.encoding_schema(msg_type)),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def agent_publishers(
    session, prefix: str, agent: str, anchors: bytes, extra: dict[str, int] | None = None
) -> dict:
    """A sensor agent's publishers (``imu``, ``ccd``, ``psd``, ``anchors`` and the ``extra``
    kinds with their message types), and its anchor map served as a queryable."""
    kinds = {"imu": codec.IMU, "ccd": codec.CCD, "psd": codec.PSD, "anchors": codec.ANCHORS}
    kinds.update(extra or {})
    pubs = {k: _publisher(session, key(prefix, agent, k), t) for k, t in kinds.items()}
    k_map = key(prefix, agent, "anchors")
    session.declare_queryable(k_map, lambda q: q.reply(k_map, anchors))
    return pubs


_ZERO6 = np.zeros((6, 6))
_LITTLE_ENDIAN = sys.byteorder == "little"  # the wire is; a native array's bytes then are


@njit(cache=True)
def _nav_head(t_s: float, M: np.ndarray, out: np.ndarray) -> None:
    """The POSE head ``t, p, q_wxyz, v`` (11 floats) of a NavState's 5x5 matrix
    ``[[R, p, v], [0, 1, 0], [0, 0, 1]]`` (gtsam ``NavState.matrix()``), in ``out``. The
    quaternion is Eigen's conversion from a rotation matrix, branch for branch, so that it
    equals gtsam's ``Rot3.toQuaternion()`` (tested); one call instead of six getters."""
    out[0] = t_s
    out[1], out[2], out[3] = M[0, 3], M[1, 3], M[2, 3]
    out[8], out[9], out[10] = M[0, 4], M[1, 4], M[2, 4]
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    if tr > 0.0:
        r = np.sqrt(tr + 1.0)
        out[4] = 0.5 * r
        r = 0.5 / r
        out[5] = (M[2, 1] - M[1, 2]) * r
        out[6] = (M[0, 2] - M[2, 0]) * r
        out[7] = (M[1, 0] - M[0, 1]) * r
        return
    i = 0
    if M[1, 1] > M[0, 0]:
        i = 1
    if M[2, 2] > M[i, i]:
        i = 2
    j = (i + 1) % 3
    k = (j + 1) % 3
    r = np.sqrt(M[i, i] - M[j, j] - M[k, k] + 1.0)
    out[5 + i] = 0.5 * r
    r = 0.5 / r
    out[4] = (M[k, j] - M[j, k]) * r
    out[5 + j] = (M[j, i] + M[i, j]) * r
    out[5 + k] = (M[k, i] + M[i, k]) * r


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    import gtsam

    q = gtsam.Rot3(R).toQuaternion()
    return np.array([q.w(), q.x(), q.y(), q.z()])


# -- simulated publisher ---------------------------------------------------------------------
def scenario_from_args(args):
    kw = {"psd": PsdSchedule(mode=args.psd_mode)} if args.sensor == "psd" else {}
    return simulate(preset(args.scenario, args.sensor, args.duration, **kw), args.seed)


def run_simulated_publisher(args) -> int:
    """Publish a simulated agent's records in (scaled) real time; serve its anchor map."""
    stop = stop_event()
    sc = scenario_from_args(args)
    doc = map_doc(sc.layout, args.sensor, sc.config.imu)
    anchors_payload = codec.encode_json(codec.ANCHORS, doc)
    with zenoh.open(config_from_args(args)) as s:
        pubs = agent_publishers(s, args.prefix, args.agent, anchors_payload, {"truth": codec.POSE})
        time.sleep(args.startup_s)  # let subscribers discover us
        pubs["anchors"].put(anchors_payload)
        t0 = time.monotonic()
        next_truth, next_map = 0.0, 1.0
        batcher = codec.ImuBatcher(getattr(args, "imu_batch", 1))
        for r in sc.records:
            if stop.is_set():
                break
            if r.t_s < args.start_s:
                continue
            wait = t0 + (r.t_s - args.start_s) / args.speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            for m in batcher.add(r):
                pubs["imu" if isinstance(m, codec.ImuBatch) else _KIND[type(m)][0]].put(
                    codec.encode(m)
                )
            if r.t_s >= next_truth:
                st = sc.trajectory.state(r.t_s)
                q = Rotation.from_matrix(st.R).as_quat()
                pubs["truth"].put(
                    codec.encode(
                        codec.PoseMsg(
                            r.t_s,
                            st.p_m,
                            np.array([q[3], q[0], q[1], q[2]]),
                            st.v_m_s,
                            np.zeros((6, 6)),
                            2,
                        )
                    )
                )
                next_truth += 0.01
            if r.t_s >= next_map:
                pubs["anchors"].put(anchors_payload)
                next_map += 1.0
        for m in batcher.flush():
            pubs["imu"].put(codec.encode(m))
        time.sleep(0.2)
    return 0


# -- fusion node -----------------------------------------------------------------------------
# The node's reorder window (record time), per estimator. The EKF re-fuses a later record
# at its own time, so its window only sets how often that happens. The fixed-lag smoother
# refuses a record older than what it has applied: on 2 cores, at a lower priority, its
# input arrives in bursts (a demo run refused 58 records and its EKF front end reset 6
# times with 50 ms); it publishes a 1 s lag anyway.
EKF_REORDER_MS = 50.0
FIXED_LAG_REORDER_MS = 300.0


class FusionNode:
    """One estimator per agent, fed from a queue. ``estimator="ekf"``: pose at IMU rate on
    ``<agent>/pose``; ``"fixed_lag"``: the fixed-lag smoother (run as its own process, GTSAM
    holds the GIL while it optimises), the newest state on ``<agent>/pose/smoothed``. Status
    at 1 Hz either way.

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
        self.s, self.prefix, self.agent = session, prefix, agent
        if estimator not in ("ekf", "fixed_lag"):
            raise ValueError(f"estimator must be 'ekf' or 'fixed_lag', got {estimator!r}")
        self.estimator = estimator
        self.smoothers: dict[str, FixedLagEstimator] = {}
        # zenoh delivers each key's samples in order, but interleaves keys (imu / ccd / psd)
        # in batches: records wait ``reorder_s`` (record time) in a heap per agent, so they
        # reach the EKF in time order and every published pose includes every record before
        # it; later ones still go in (the EKF re-fuses them at their own time).
        if reorder_s is None:  # the estimator's default (above)
            reorder_s = 1e-3 * (
                FIXED_LAG_REORDER_MS if estimator == "fixed_lag" else EKF_REORDER_MS
            )
        self.reorder_s = reorder_s
        self._heaps: dict[str, list] = defaultdict(list)
        self._newest: dict[str, float] = {}
        self._last_pose_t: dict[str, float] = {}
        self._seq = 0
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.ekfs: dict[str, EkfEstimator] = {}
        self.pending: dict[str, list] = defaultdict(list)
        self.refused: dict[str, int] = defaultdict(int)
        self.counts: dict[str, int] = defaultdict(int)  # records handed to the EKF
        self.received_ok: dict[str, int] = defaultdict(int)  # valid sensor records received
        self.errors: dict[str, int] = defaultdict(int)
        self.latency: deque[float] = deque(maxlen=5000)  # the status's window
        self.map_timeout_s = map_timeout_s
        self.received: list | None = [] if os.environ.get("LUMENPOSE_DUMP_ORDER") else None
        self._pubs: dict[tuple[str, str], object] = {}
        self._map_asked: dict[str, float] = {}
        self._out: list = []  # (agent, POSE body, t_rx) made while handling one message
        self._tail: dict[str, tuple] = {}  # agent -> (P, its packed POSE tail)
        self._head = np.empty(11)  # the POSE head being packed (native float64)
        self._rate_base: dict[str, tuple] = {}  # agent -> (time, counts) of the last status
        self._subs = [
            session.declare_subscriber(f"{prefix}/{agent}/{k}", self._on_sample)
            for k in ("imu", "ccd", "psd", "anchors")
        ]

    def _on_sample(self, sample) -> None:  # zenoh thread: no work here
        self.q.put((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

    def _pub(self, agent: str, kind: str, msg_type: int):
        k = (agent, kind)
        if k not in self._pubs:
            self._pubs[k] = _publisher(self.s, key(self.prefix, agent, kind), msg_type)
        return self._pubs[k]

    def _query_map(self, agent: str) -> None:
        """Ask for the agent's anchor map without waiting: the reply comes back through the
        queue as an ``anchors`` payload (re-asked every ``map_timeout_s`` until it does)."""
        now = time.monotonic()
        if now - self._map_asked.get(agent, -np.inf) < self.map_timeout_s:
            return
        self._map_asked[agent] = now
        k = key(self.prefix, agent, "anchors")

        def on_reply(reply, k=k) -> None:  # zenoh thread: no work here
            if reply.ok is not None:
                self.q.put((k, reply.ok.payload.to_bytes(), time.monotonic()))

        self.s.get(k, on_reply, timeout=self.map_timeout_s)

    def step(self, timeout_s: float = 0.05) -> bool:
        try:
            k, payload, t_rx = self.q.get(timeout=timeout_s)
        except queue.Empty:
            return False
        agent, kind = agent_of(self.prefix, k)
        if self.received is not None:
            self.received.append((k, payload))
        try:
            # an IMU message as its 7 floats (no record, no arrays: the path at IMU rate);
            # anything else as its record or message
            msg = codec.imu_values(payload) if kind == "imu" else None
            if msg is None:
                msg = codec.decode(payload)
        except codec.DecodeError as exc:
            self.refused[agent] += 1
            log.warning("refused payload on %s: %s", k, exc)
            return True
        items = msg.samples if isinstance(msg, codec.ImuBatch) else (msg,)
        if kind != "anchors":
            self.received_ok[agent] += len(items)
        if kind == "anchors":
            if agent not in self.ekfs:
                try:
                    self._start(agent, config_from_doc(msg))
                except codec.DecodeError as exc:
                    self.refused[agent] += 1
                    log.warning("refused anchor map on %s: %s", k, exc)
            return True
        if agent not in self.ekfs:
            self.pending[agent].extend(items)
            self._query_map(agent)
            if len(self.pending[agent]) > 20000:  # bounded while no map is known
                self.pending[agent] = self.pending[agent][-10000:]
            return True
        for m in items:
            self._push(agent, m, t_rx)
        self._publish_poses(batch=len(items) > 1)
        return True

    def _pose_body(self, agent: str, t_s: float, ekf: EkfEstimator) -> bytes:
        """The POSE body of the newest state. Its covariance (the epoch's, shared by every
        IMU sample until the next epoch) is packed once per epoch; per sample only the head
        (time, position, attitude, velocity), from the EKF's state matrix at IMU rate (its
        compiled mirror of the PIM: no GTSAM call) in one compiled call."""
        _nav_head(t_s, ekf.predict_now_matrix(), self._head)
        P = ekf.P
        cached = self._tail.get(agent)
        if cached is None or cached[0] is not P:
            cached = self._tail[agent] = (P, codec.pose_tail(P[:6, :6]))
        head = self._head if _LITTLE_ENDIAN else self._head.astype("<f8")
        return head.tobytes() + cached[1]

    def _publish_poses(self, batch: bool) -> None:
        """The poses made while handling one message: one POSEBATCH per agent if that
        message was an IMU batch, else one POSE each."""
        if not self._out:  # most optical records make no pose
            return
        out, self._out = self._out, []
        by_agent: dict[str, list] | None = defaultdict(list) if batch else None
        for agent, body, t_rx in out:
            if by_agent is None:
                self._pub(agent, "pose", codec.POSE).put(codec.pose_payload([body]))
            else:
                by_agent[agent].append(body)
            if t_rx is not None:
                self.latency.append(time.monotonic() - t_rx)
        for agent, bodies in (by_agent or {}).items():
            self._pub(agent, "pose", codec.POSE).put(codec.pose_payload(bodies))

    def _push(self, agent: str, msg, t_rx) -> None:
        """``msg``: a record, or an IMU sample as its floats (:func:`codec.imu_values`)."""
        h = self._heaps[agent]
        imu = type(msg) is tuple
        t_s = msg[0] if imu else msg.t_s
        newest = self._newest.get(agent, -np.inf)
        if t_s > newest:
            self._newest[agent] = newest = t_s
        if not h and t_s <= newest - self.reorder_s:
            self._fuse(agent, msg, t_rx)  # nothing waits and it is due: no heap round trip
            return
        self._seq += 1
        imu = imu or isinstance(msg, ImuSample)
        heapq.heappush(h, (t_s, 0 if imu else 1, self._seq, msg, t_rx))
        while h and h[0][0] <= newest - self.reorder_s:
            _, _, _, m, tr = heapq.heappop(h)
            self._fuse(agent, m, tr)

    def flush(self) -> None:
        for agent, h in self._heaps.items():
            while h:
                _, _, _, m, tr = heapq.heappop(h)
                self._fuse(agent, m, tr)
        self._publish_poses(batch=False)

    def _start(self, agent: str, cfg: FusionConfig) -> None:
        if self.estimator == "fixed_lag":
            # the node's heap already puts records in time order: a second 50 ms window
            # inside the smoother would only delay its poses
            self.smoothers[agent] = FixedLagEstimator(
                replace(cfg, reorder_s=0.0), record_online=True
            )
            self.ekfs[agent] = self.smoothers[agent].ekf
        else:
            self.ekfs[agent] = EkfEstimator(cfg, mirror_imu=True)  # a pose per IMU sample
        # the first status's rates run from here (records that waited for the map included)
        self._rate_base[agent] = (time.monotonic(), (0, 0, 0))
        log.info(
            "agent %s: anchor map with %d anchors, %s started",
            agent,
            len(cfg.layout),
            self.estimator,
        )
        for m in self.pending.pop(agent, []):
            self._push(agent, m, None)
        self._publish_poses(batch=False)

    def _fuse(self, agent: str, msg, t_rx) -> None:
        self.counts[agent] += 1
        sm = self.smoothers.get(agent) if self.smoothers else None
        if sm is None:
            ekf = self.ekfs[agent]
            imu = type(msg) is tuple  # an IMU sample's floats
            try:
                if imu:
                    ekf.process_imu_values(msg)
                else:
                    ekf.process(msg)
            except LumenposeError as exc:
                self._refused_record(agent, exc)
                return
            if (imu or type(msg) is ImuSample) and ekf.initialized:
                # the pose is the EKF's newest state, stamped with its own time: after a
                # late sample (re-fused by a replay) that is a newer epoch's, not the
                # sample's (stamped with the sample's, a 150 ms burst put poses 187 mm off);
                # a pose is published only when that time moves on
                t_now = ekf.t_now_s
                if t_now > self._last_pose_t.get(agent, -np.inf):
                    self._last_pose_t[agent] = t_now
                    self._out.append((agent, self._pose_body(agent, t_now, ekf), t_rx))
            return
        n_before = len(sm.online)
        try:
            sm.process(ImuSample.of_values(msg) if type(msg) is tuple else msg)
        except LumenposeError as exc:
            self._refused_record(agent, exc)
            return
        except RuntimeError as exc:  # GTSAM's: the smoother restarts from its EKF
            self.errors[agent] += 1
            log.warning("agent %s: smoother failed on a record: %s", agent, exc)
            return
        # the smoother: the newest state's estimate, on pose/smoothed
        o = sm.online
        for k in range(n_before, len(o)):
            self._pub(agent, "pose/smoothed", codec.POSE).put(
                codec.encode(
                    codec.PoseMsg(o.t_s[k], o.p_m[k], _quat_wxyz(o.R[k]), np.zeros(3), _ZERO6, 1)
                )
            )

    def _refused_record(self, agent: str, exc: LumenposeError) -> None:
        self.errors[agent] += 1
        log.info("agent %s: record refused: %s", agent, exc)

    def publish_status(self) -> None:
        lat = np.array(self.latency) * 1e3
        now = time.monotonic()
        for agent, ekf in self.ekfs.items():
            c = ekf.counters
            # rates over the last status period: records received, IMU, optical
            counts = (self.received_ok[agent], c.imu, c.ccd + c.psd)
            t_prev, prev = self._rate_base.get(agent, (now, counts))
            dt = now - t_prev
            rates = [(a - b) / dt if dt > 0 else None for a, b in zip(counts, prev, strict=True)]
            self._rate_base[agent] = (now, counts)
            doc = {
                "agent": agent,
                "records": self.counts[agent],
                "received": self.received_ok[agent],
                "refused_payloads": self.refused[agent],
                "refused_records": self.errors[agent],
                "imu": c.imu,
                "ccd": c.ccd,
                "psd": c.psd,
                "readings_fused": c.readings_fused,
                "gate_rejects": c.gate_rejects,
                "replays": c.replays,
                "resets": c.resets,
                "late_refused": c.late_refused,
                "initialized": ekf.initialized,
                "latency_ms_median": float(np.median(lat)) if lat.size else None,
                "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
                "t_s": ekf.trajectory().t_s[-1] if len(ekf.trajectory()) else None,
                "received_per_s": rates[0],
                "imu_per_s": rates[1],
                "optical_per_s": rates[2],
            }
            doc["estimator"] = self.estimator
            kind = "status"
            if agent in self.smoothers:
                doc["smoother_resets"] = self.smoothers[agent].resets
                doc["smoothed_states"] = len(self.smoothers[agent].online)
                kind = "status/smoothed"
            self._pub(agent, kind, codec.STATUS).put(codec.encode_json(codec.STATUS, doc))


def warm_up_estimators() -> float:
    """Run the EKF briefly on a simulated CCD and PSD hover, so that its compiled kernels
    are loaded (or, on a fresh checkout, compiled: seconds) before the first record
    arrives instead of stalling it (~0.1 s with the cache: the node's p99 latency).
    Returns the seconds it took."""
    t0 = time.perf_counter()
    for sensor in ("ccd", "psd"):
        sc = simulate(preset("hover", sensor, 0.5), 0)
        cfg = FusionConfig.from_scenario(sc)
        decoded = [codec.decode(codec.encode(r)) for r in sc.records]  # read-only IMU views
        for records in (sc.records, decoded):
            ekf = EkfEstimator(cfg, mirror_imu=True)
            ekf.run(records)
            ekf.predict_now_matrix()  # the pose at IMU rate's kernel
        ekf = EkfEstimator(cfg, mirror_imu=True)  # as the node: IMU messages as floats
        for r in sc.records:
            v = codec.imu_values(codec.encode(r))
            if v is None:
                ekf.process(r)
            else:
                ekf.process_imu_values(v)
    _nav_head(0.0, np.eye(5), np.empty(11))  # the node's own kernel
    return time.perf_counter() - t0


def run_fusion_node(args) -> int:
    stop = stop_event()
    if getattr(args, "nice", 0):  # >= 0: the parser's type
        os.nice(args.nice)
    log.info("estimator kernels ready in %.2f s", warm_up_estimators())
    # what is alive now (gtsam, numba, scipy: ~160 000 objects) lives as long as the node:
    # frozen, the collector's full passes skip it (one took 45 ms, a latency spike)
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


# -- recorder / replay -----------------------------------------------------------------------
def run_recorder(args) -> int:
    from .logs import McapLogWriter

    stop = stop_event()
    q: queue.SimpleQueue = queue.SimpleQueue()
    with zenoh.open(config_from_args(args)) as s, McapLogWriter(args.out) as w:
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
    from .logs import read_log

    stop = stop_event()
    msgs = read_log(args.log)
    with zenoh.open(config_from_args(args)) as s:
        pubs = {}
        time.sleep(args.startup_s)
        t0_log = msgs[0][2] if msgs else 0
        t0 = time.monotonic()
        for k, payload, t_ns in progress(msgs, desc="replay", unit="msg"):
            if stop.is_set():
                break
            if args.prefix_from and k.startswith(args.prefix_from + "/"):
                k = args.prefix + k[len(args.prefix_from) :]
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
        time.sleep(0.2)
    print(json.dumps({"replayed": len(msgs)}), file=sys.stderr)
    return 0


def run_relay(args) -> int:
    """A do-nothing node (the latency baseline): every ``<agent>/imu`` sample is republished
    unchanged on ``<agent>/pose`` from the main loop, through the same queue as the node."""
    stop = stop_event()
    q: queue.SimpleQueue = queue.SimpleQueue()
    with zenoh.open(config_from_args(args)) as s:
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
                pubs[out] = _publisher(s, out, codec.POSE)
            pubs[out].put(payload)
    return 0
