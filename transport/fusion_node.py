"""The fusion node (``lumenpose fuse``): one estimator per agent, fed from the network.

zenoh callbacks only put payloads on a queue; the node's loop decodes them and hands each
agent's records to its estimator as they come (zenoh delivers each key in order but
interleaves the keys): a detection ahead of the IMU is held until the IMU reaches it
(:meth:`FusionNode._merge`), one behind it is fused at its own time by the EKF's replay;
a :class:`~lumenpose.fusion.ordering.ReorderWindow` of ``reorder_s`` record time (0 for
the EKF by default) can hold every record first. ``estimator="ekf"``: a pose per IMU
sample on ``<agent>/pose`` (the EKF's state and covariance at that sample's instant,
:meth:`EkfEstimator.state_now`);
``"fixed_lag"``: the fixed-lag smoother (its own process: GTSAM holds the GIL while it
optimises), the newest state on ``<agent>/pose/smoothed``. Status once a second.
"""

from __future__ import annotations

import bisect
import gc
import logging
import math
import os
import pickle
import queue
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace

import numpy as np

from lumenpose.fusion import adaptive
from lumenpose.fusion.config import FusionConfig
from lumenpose.fusion.ekf import EkfEstimator, StateNow
from lumenpose.fusion.graph import FixedLagEstimator
from lumenpose.fusion.ordering import ReorderWindow
from lumenpose.sensors import registry
from lumenpose.sensors.errors import LumenposeError
from lumenpose.sensors.frames import quat_wxyz
from lumenpose.sensors.imu import INSTANTANEOUS, INTERVAL_AVERAGE
from lumenpose.sensors.records import ImuSample
from lumenpose.sensors.scenario import MAIN_SENSORS, preset, simulate

from . import codec
from .anchors import load_map, map_hash
from .clocks import SourceClock
from .configfile import ConfigError, Settings
from .ratelog import RateLimitedLog, TokenBucket
from .session import announce_ready, reliable_publisher, session_from_args, stop_event
from .topics import agent_of, key, node_key, record_kinds

log = logging.getLogger("lumenpose")

# The node's reorder window (record time), per estimator. The EKF fuses a record when it
# arrives and re-fuses a later one at its own time (a replay from its checkpoint before
# it): no window, so that a pose waits for nothing; a window only sets how often a replay
# happens, at the cost of its length in latency. The fixed-lag smoother
# refuses a record older than what it has applied: on 2 cores, at a lower priority, its
# input arrives in bursts; it publishes a 1 s lag anyway.
EKF_REORDER_MS = 0.0
FIXED_LAG_REORDER_MS = 300.0
_ZERO6 = np.zeros((6, 6))
#: the 3 bytes every lumenpose payload starts with, one per readable version
_HEADERS = frozenset(codec.MAGIC + bytes([v]) for v in codec.READABLE)
PENDING_MAX = 5000  # records held per agent while its anchor map is unknown (5 s of IMU)
QUEUE_MAX = 50_000  # payloads waiting for the loop; more are dropped and counted
#: IMU payloads waiting in a row in an agent's inbox are fused as one batch, up to this many
#: (a turn's length: ~10 ms of work at 1 kHz, then the next agent's turn)
COALESCE_MAX = 100
#: An agent whose oldest payload has waited this long in the node (wall time) cannot be
#: kept up with: what its estimator spends on is dropped from the oldest on, counted, until
#: it is within SHED_TO_S of now, instead of falling seconds behind. The EKF's cost is per
#: IMU sample (a propagation and a pose each): its IMU payloads are shed (``imu_shed``; it
#: bridges them as an IMU gap), never its detections (each is a fix; on a held IMU sample
#: it fuses it). The fixed-lag smoother's cost is per detection (a state and a window
#: update each, ~5 ms against ~0.15 ms per IMU sample): its detections are shed
#: (``optical_shed``), never its IMU (a gap between states would leave them to bearings
#: alone; the IMU's dead reckoning between the fixes either side stays within mm).
#: Not before its estimator has run for SHED_AFTER_S (its start-up graph holds the loop, up
#: to a second on a busy machine: that backlog is worked off, not shed, or the new filter
#: would start on a gap).
SHED_AFTER_S = 1.0
#: ... and once it sheds, it drops every IMU payload that has waited more than this: one
#: gap, then current (shedding only what passed SHED_AFTER_S kept a node at capacity 1 s
#: behind for good, dropping a quarter of the IMU in small gaps)
SHED_TO_S = 0.2
#: an optical record ahead of the IMU is held at most this long (wall time) for the IMU
HOLD_MAX_S = 0.5
MAX_AGENTS = 64  # agents a node takes; payloads of more are refused and counted
IDLE_S = 60.0  # an agent with no payload for this long is forgotten
CONVERGED_M = 0.005  # position sigma (3-D) under which poses are published after a start:
#                       the error is then under 2 CONVERGED_M (10 mm) at 99 %
NEW_TRACK_S = 1.0  # poses this long after a (re)start carry NEW_TRACK
#: ... and a sigma alone does not make a start converged: a start on a wrong hypothesis can
#: be confident (seen once: 4.9 m off under a 5 mm sigma after a publisher restart in fast
#: flight). Poses wait also for this many readings fused since the filter's (re)start, the
#: newest gated one accepted: a wrong start rejects what it sees.
CONSISTENT_READINGS = 8
#: ... nor while the gate rejects more than CONVERGE_REJECTS of the readings over the last
#: GATE_WINDOW_S; a converged agent whose gate rejects more than DEGRADED_REJECTS of them
#: is flagged DEGRADED (multipath, an occlusion edge; or a state going wrong)
GATE_WINDOW_S = 0.25
CONVERGE_REJECTS = 0.1
DEGRADED_REJECTS = 0.5
NODE_COUNTS = ("queue_dropped", "agents_refused", "agents_expired")


def _accepts() -> dict[str, tuple[type, ...]]:
    """What each key accepts: anything else on it is refused and counted, however
    well-formed (``imu``: samples and batches; a sensor kind's key: its records)."""
    return {"imu": (ImuSample, codec.ImuBatch),
            **{k.name: (k.record_type,) for k in registry.kinds()}}  # fmt: skip


MAX_LEAD_S = 10.0  # a record this far ahead of the agent's newest is refused (a bad clock)
MAX_BACK_S = 2.0  # ... or this far behind (no estimator takes it: the EKF's history is 0.5 s)
REBASE_S = 0.5  # a new clock without a new session: records on it alone for this long
#: A late record (older than the agent's newest) is fused by a replay, which re-fuses the
#: records after the checkpoint before it: at most this many re-fused records per agent and
#: second (in bursts of as many; a replay from 0.5 s back re-fuses ~700 records at 1 kHz,
#: ~25 ms; one from 2 ms back, a few). A late record beyond that budget is skipped and
#: counted: the node goes on with the newest records instead of falling behind on old ones.
#: (Skipping late records whenever the queue is behind was tried: the late IMU samples it
#: skipped in a flood cost 20 mm; each one's replay is small.)
REPLAYED_RECORDS_PER_S = 20_000.0


def _records_of(msg) -> tuple:
    """The records a record key's message carries: an IMU batch's samples, else itself."""
    return msg.samples if isinstance(msg, codec.ImuBatch) else (msg,)


def _held_time(item) -> float:
    return item[0].t_s


def _clock() -> SourceClock:
    """An agent's record clock: a new time base after 50 records and REBASE_S on it alone."""
    return SourceClock(MAX_LEAD_S, MAX_BACK_S, rebase_after=50, rebase_s=REBASE_S)


def _replay_budget() -> TokenBucket:
    return TokenBucket(REPLAYED_RECORDS_PER_S, burst=REPLAYED_RECORDS_PER_S)


def _check_covariance(P: np.ndarray) -> None:
    """After an update: a covariance not finite or not symmetric is a failed estimator."""
    if not np.isfinite(P).all():
        raise FloatingPointError("the covariance is not finite")
    if np.abs(P - P.T).max() > 1e-9 * np.abs(P).max():
        raise FloatingPointError("the covariance is not symmetric")


def pose_msg(state: StateNow, flags: int = 0) -> codec.PoseMsg:
    """The POSE message of the EKF's state at one instant (:meth:`EkfEstimator.state_now`):
    the pose with the ``[omega, p]`` block of its covariance at that same instant."""
    return codec.PoseMsg(
        state.t_s, state.p_m, quat_wxyz(state.R), state.v_m_s, state.pose_cov, flags
    )


@dataclass
class Agent:
    """One agent's state in the node: its estimator (once its anchor map is known), its
    reorder window, its publishers and its counters."""

    name: str
    window: ReorderWindow
    ekf: EkfEstimator | None = None  # the EKF, or the fixed-lag smoother's front end
    map_hash: str | None = None  # the map it runs on (:func:`anchors.map_hash`)
    map_conflicts: int = 0  # maps received that differ from it: refused
    session: str | None = None  # its publisher's session (the map's ``session``)
    converged: bool = False  # poses are published (:meth:`FusionNode._publishable`)
    track_t0_s: float = -np.inf  # the first pose time after the last (re)start
    #: the EKF's (re)start being checked (``x.t_started_s``) and its readings_fused then
    start_seen: tuple[float, int] = (np.nan, 0)
    #: (t_s, readings_fused, gate_rejects) at the poses of the last GATE_WINDOW_S
    gate_window: deque = field(default_factory=deque)
    withheld: int = 0  # poses not published: not converged yet, or lost
    #: its record times (:class:`~.clocks.SourceClock`): implausible ones are refused
    clock: SourceClock = field(default_factory=_clock)
    #: new time bases, by cause: ``session`` (a new publisher session), ``clock`` (its
    #: times jumped for good without one); each restarts its estimator
    time_bases: Counter = field(default_factory=Counter)
    last_rx_s: float = 0.0  # monotonic time of its last payload (idle agents expire)
    smoother: FixedLagEstimator | None = None
    pending: list = field(default_factory=list)  # records that came before the map
    #: optical records held until the IMU reaches them: (record, arrival, held since)
    held: deque = field(default_factory=deque)
    map_asked_s: float = -np.inf
    last_pose_t_s: float = -np.inf
    received: int = 0  # valid sensor records received
    records: int = 0  # handed to the estimator
    refused_payloads: int = 0  # payloads that did not decode
    refused_records: int = 0  # records the estimator refused (late, unknown anchor, ...)
    estimator_failures: int = 0  # errors inside the estimator, or a non-finite state:
    # each restarts this agent's estimator (the others go on)
    rate_base: tuple | None = None  # (time, counts) at the last status
    pubs: dict = field(default_factory=dict)
    #: its payloads waiting for the loop: (key, kind, payload, arrival)
    inbox: deque = field(default_factory=deque)
    imu_shed: int = 0  # IMU payloads dropped unread: the node could not keep up (SHED_AFTER_S)
    optical_shed: int = 0  # detections dropped unread, likewise (the fixed-lag smoother's)
    shed_mark: float = -math.inf  # arrivals before it were judged by the last shedding pass
    #: (its estimator, wall time) since when it runs: no shedding in the first SHED_AFTER_S
    running_since: tuple = (None, 0.0)
    #: records replays may re-fuse (REPLAYED_RECORDS_PER_S); late records beyond: skipped
    replay_budget: TokenBucket = field(default_factory=_replay_budget)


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
        anchors: dict | None = None,
        max_agents: int = MAX_AGENTS,
        idle_s: float = IDLE_S,
        converged_m: float = CONVERGED_M,
        lost_m: float | None = None,
        ros2=None,
        settings: Settings | None = None,
    ):
        """``anchors``: the map every agent runs on (``--anchors FILE``); without it, each
        agent's first valid map is pinned. Either way a map that differs is refused and
        counted (``map_conflicts``). ``converged_m`` / ``lost_m``: the position sigma
        (root of the covariance's trace) under which an agent's poses start to be published
        after a (re)start, and over which they stop again until it is back under
        ``converged_m``; between the two they carry ``DEGRADED``. ``lost_m`` None: each
        agent's own ``lost_sigma_m``, the sigma at which its filter restarts (100 mm by
        default; a Crazyflie log's map states 1 m: a deck with one station in view is
        uncertain along its ray, not lost). ``ros2``: a
        :class:`~.ros2.Ros2Output` that also publishes every pose for ROS 2 (``--ros2``).
        ``settings``: a calibration and tuning over every agent's map (``--config``'s
        ``[tuning]``, ``--calibration``: :class:`~.configfile.Settings`); a map it does
        not fit is refused like a malformed one."""
        if estimator not in ("ekf", "fixed_lag"):
            raise ValueError(f"estimator must be 'ekf' or 'fixed_lag', got {estimator!r}")
        self.s, self.prefix, self.estimator = session, prefix, estimator
        if reorder_s is None:  # the estimator's default (above)
            reorder_s = 1e-3 * (
                FIXED_LAG_REORDER_MS if estimator == "fixed_lag" else EKF_REORDER_MS
            )
        self.reorder_s = reorder_s
        self.map_timeout_s = map_timeout_s
        self.anchors = anchors
        self.settings = settings or Settings()
        self.max_agents, self.idle_s = max_agents, idle_s
        self.converged_m, self.lost_m = converged_m, lost_m
        self.ros2 = ros2
        self.agents: dict[str, Agent] = {}
        #: payloads from the zenoh threads; the loop sorts them into each agent's inbox
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self._turns: deque[Agent] = deque()  # agents with payloads waiting, in turn
        self.warn = RateLimitedLog(log)
        #: node-wide: ``queue_dropped``, ``agents_refused`` (over ``max_agents``),
        #: ``agents_expired`` (NODE_COUNTS)
        self.counts: Counter[str] = Counter()
        self.started_s = time.monotonic()
        self._node_pub = None
        #: payloads refused in the zenoh thread, by agent name ("": beyond max_agents names)
        self._door: Counter[str] = Counter()
        self._door_lock = threading.Lock()
        self._door_logged = 0
        self.latency: deque[float] = deque(maxlen=5000)  # the status's window
        self.received: list | None = [] if os.environ.get("LUMENPOSE_DUMP_ORDER") else None
        self._out: list = []  # (agent, PoseMsg, t_rx) made while handling one message
        self._accepts = _accepts()
        self._subs = [
            session.declare_subscriber(f"{prefix}/{agent}/{k}", self._on_sample)
            for k in (*record_kinds(), "anchors")
        ]

    def _on_sample(self, sample) -> None:  # zenoh thread: next to no work here
        payload = sample.payload.to_bytes()
        if payload[:3] not in _HEADERS:  # not a lumenpose message: refused at the door, so that
            # a flood of noise costs the loop nothing (counted per agent, logged by status)
            name = agent_of(self.prefix, str(sample.key_expr))[0]
            with self._door_lock:  # by agent name, for at most max_agents names
                known = name in self._door or len(self._door) <= self.max_agents
                self._door[name if known else ""] += 1
            return
        if self.q.qsize() >= QUEUE_MAX:  # the loop is far behind: drop, never grow
            self.counts["queue_dropped"] += 1
            return
        self.q.put((str(sample.key_expr), payload, time.monotonic()))

    def _agent(self, name: str) -> Agent | None:
        a = self.agents.get(name)
        if a is None:
            if len(self.agents) >= self.max_agents:
                self.counts["agents_refused"] += 1
                self.warn(logging.WARNING, "agents", "agent %s refused: %d agents already",
                          name, self.max_agents)  # fmt: skip
                return None
            a = self.agents[name] = Agent(name, ReorderWindow(self.reorder_s))
            if self.anchors is not None:
                cfg = self.settings.config(self.anchors, name=name)
                self._start(a, cfg, map_hash(self.anchors))
        a.last_rx_s = time.monotonic()
        return a

    def _pub(self, a: Agent, kind: str, msg_type: int):
        p = a.pubs.get(kind)
        if p is None:
            p = a.pubs[kind] = reliable_publisher(self.s, key(self.prefix, a.name, kind), msg_type)
        return p

    # -- the loop --------------------------------------------------------------------------
    def step(self, timeout_s: float = 0.05) -> bool:
        """Handle one payload (waiting up to ``timeout_s`` for one); False if there was none.

        Fair under load: the payloads taken from :attr:`q` wait in their agent's inbox, and
        the agents take turns, one payload each (or a run of IMU payloads waiting in a row,
        up to COALESCE_MAX, as one batch: :meth:`_handle_imu_run`), so that an agent that
        costs more (a burst, a replay, a start-up) delays only itself; one that falls more
        than SHED_AFTER_S behind sheds what its estimator spends on (:meth:`_shed`)."""
        self._sort_intake(timeout_s if not self._turns else 0.0)
        if not self._turns:  # nothing came: held records are released on time all the same
            before = time.monotonic() - HOLD_MAX_S
            for a in self.agents.values():
                if a.held:
                    self._release_held(a, before)
            return False
        a = self._turns.popleft()
        self._shed(a)
        box = a.inbox
        item = box.popleft()
        if item[1] == "imu" and box and box[0][1] == "imu":
            run = [item]  # behind: the IMU payloads queued in a row, fused as one batch
            while box and box[0][1] == "imu" and len(run) < COALESCE_MAX:
                run.append(box.popleft())
            if box:
                self._turns.append(a)
            self._handle_imu_run(a, run)
            return True
        if box:
            self._turns.append(a)
        self._handle(a, *item)
        return True

    def pending(self) -> int:
        """Payloads waiting for the loop (in the intake queue and the agents' inboxes)."""
        return self.q.qsize() + sum(len(a.inbox) for a in self._turns)

    def _sort_intake(self, timeout_s: float) -> None:
        """Move every payload waiting in :attr:`q` to its agent's inbox (waiting up to
        ``timeout_s`` for the first)."""
        q = self.q
        try:
            item = q.get(timeout=timeout_s) if timeout_s > 0 else q.get_nowait()
        except queue.Empty:
            return
        while True:
            k, payload, t_rx = item
            if self.received is not None:
                self.received.append((k, payload))
            name, kind = agent_of(self.prefix, k)
            a = self._agent(name)
            if a is not None:
                if not a.inbox:
                    self._turns.append(a)
                a.inbox.append((k, kind, payload, t_rx))
            try:
                item = q.get_nowait()
            except queue.Empty:
                return

    def _shed(self, a: Agent) -> None:
        """Once its oldest payload has waited more than SHED_AFTER_S, drop the agent's IMU
        payloads (the EKF's) or detections (the fixed-lag smoother's) that have waited more
        than SHED_TO_S, oldest first, if its estimator has run for SHED_AFTER_S (the module
        constants' docstrings)."""
        box, ekf = a.inbox, a.ekf
        if ekf is None or box[0][3] is None:
            return
        now = time.monotonic()
        if not ekf.initialized or a.running_since[0] is not ekf:
            a.running_since = (ekf if ekf.initialized else None, now)
            return
        if now - a.running_since[1] < SHED_AFTER_S:
            return  # the backlog its start-up graph held up is worked off first
        if box[0][3] >= now - SHED_AFTER_S or box[0][3] < a.shed_mark:
            return  # (the head was kept by the last pass: the run it left is worked off)
        too_old = a.shed_mark = now - SHED_TO_S  # back to near now: one gap, not a trickle
        optical = a.smoother is not None  # what this agent's estimator spends on
        kept, shed = deque(), 0
        while box and box[0][3] is not None and box[0][3] < too_old:
            item = box.popleft()
            if (item[1] != "imu" if optical else item[1] == "imu") and item[1] != "anchors":
                shed += 1
            else:
                kept.append(item)
        box.extendleft(reversed(kept))
        if shed:
            what = "detection" if optical else "IMU"
            if optical:
                a.optical_shed += shed
            else:
                a.imu_shed += shed
            self.warn(logging.WARNING, f"shed/{a.name}",
                      "agent %s: %d %s payloads over %.1f s old dropped (the node is behind)",
                      a.name, shed, what, SHED_AFTER_S)  # fmt: skip

    def _handle(self, a: Agent, k: str, kind: str, payload: bytes, t_rx) -> None:
        """Decode one payload of agent ``a`` on key ``k`` and hand on what it carries."""
        msg = self._decoded(a, k, kind, payload)
        if msg is None:
            return
        if kind == "anchors":
            self._on_map(a, k, msg)
            return
        self._take(a, msg, t_rx)

    def _handle_imu_run(self, a: Agent, run: list) -> None:
        """IMU payloads that waited in a row in the agent's inbox (the node is behind):
        each decoded and refused on its own, their samples fused as one batch (one call
        into the estimator, the poses in one POSEBATCH, as for a wire batch) if in time
        order, else one by one. Stamped with the oldest payload's arrival, as a batch is."""
        samples: list = []
        for k, kind, payload, _ in run:
            msg = self._decoded(a, k, kind, payload)
            if msg is not None:
                samples.extend(_records_of(msg))
        if not samples:
            return
        t = [s.t_s for s in samples]
        if len(samples) > 1 and all(t0 < t1 for t0, t1 in zip(t[:-1], t[1:], strict=True)):
            self._take(a, codec.ImuBatch(tuple(samples)), run[0][3])
            return
        for s in samples:
            self._take(a, s, run[0][3])

    def _decoded(self, a: Agent, k: str, kind: str, payload: bytes):
        """The payload's message, or None: refused (not decodable, or not what ``kind``'s
        key carries) and counted."""
        try:
            msg = codec.decode(payload)
            if kind == "anchors" and codec.peek_type(payload) != codec.ANCHORS:
                raise codec.DecodeError("anchors: not an ANCHORS message")
            if kind != "anchors" and not isinstance(msg, self._accepts[kind]):
                raise codec.DecodeError(f"{kind}: a {type(msg).__name__} is not accepted here")
        except codec.DecodeError as exc:
            a.refused_payloads += 1
            self.warn(logging.WARNING, "payload", "refused payload on %s: %s", k, exc)
            return None
        return msg

    def _take(self, a: Agent, msg, t_rx) -> None:
        """Hand a record, or an IMU batch's samples, to the agent's estimator."""
        items = self._plausible(a, _records_of(msg))
        a.received += len(items)
        if a.ekf is None:
            a.pending.extend(items)
            del a.pending[:-PENDING_MAX]  # bounded while no map is known
            self._query_map(a)
            return
        if (
            isinstance(msg, codec.ImuBatch)
            and len(items) == len(msg.samples)
            and a.smoother is None
            and a.window.window_s == 0.0
            and not len(a.window)
        ):
            self._fuse_imu_batch(a, msg, t_rx)  # one call into the estimator
        else:
            for r in items:
                for due, t in a.window.push(r, t_rx):
                    self._merge(a, due, t)
        self._release_held(a, time.monotonic() - HOLD_MAX_S)
        self._publish_poses(batch=len(items) > 1)

    def flush(self) -> None:
        """Fuse every record still waiting in a reorder window, or held for the IMU."""
        for a in self.agents.values():
            for r, t_rx in a.window.flush():
                self._merge(a, r, t_rx)
            self._release_held(a, np.inf)
        self._publish_poses(batch=False)

    def _merge(self, a: Agent, record, t_rx) -> None:
        """Merge the agent's IMU and optical streams (each in order on its key) into time
        order: an optical record ahead of the IMU by more than the filter's ``imu_gap_s``
        (which the filter would take for an IMU gap) is held until the IMU reaches it, or
        for HOLD_MAX_S of wall time (a real gap). zenoh keeps each key's order, not the
        order between keys: under load one key's records come hundreds of ms behind the
        other's, and each late IMU sample would cost a replay."""
        if type(record) is ImuSample:
            held = a.held
            while held and held[0][0].t_s <= record.t_s:  # reached: before it in time order
                self._fuse(a, *held.popleft()[:2])
            self._fuse(a, record, t_rx)
            return
        ekf = a.ekf
        if (
            t_rx is not None
            and ekf is not None
            and ekf.initialized
            and (a.held or record.t_s > ekf.t_imu_s + ekf.config.imu_gap_s)
        ):
            bisect.insort(a.held, (record, t_rx, time.monotonic()), key=_held_time)
            return
        self._fuse(a, record, t_rx)

    def _fuse_imu_batch(self, a: Agent, msg: codec.ImuBatch, t_rx) -> None:
        """An IMU batch in one :meth:`EkfEstimator.process_batch` call (or one per part
        between the held detections it reaches, each fused before the first sample at or
        after it, as :meth:`_merge` fuses them), a pose per sample as :meth:`_fuse` makes."""
        t, g, acc = msg.arrays()
        i, n = 0, t.size
        while i < n:
            j = n
            if a.held:  # the held detections up to this part's end go before it
                j = max(i, min(n, int(np.searchsorted(t, a.held[0][0].t_s, side="left"))))
            if j > i:
                self._fuse_part(a, t[i:j], g[i:j], acc[i:j], t_rx)
                i = j
            if i < n:
                while a.held and a.held[0][0].t_s <= t[i]:
                    self._fuse(a, *a.held.popleft()[:2])
                self._fuse_part(a, t[i : i + 1], g[i : i + 1], acc[i : i + 1], t_rx)
                i += 1

    def _fuse_part(self, a: Agent, t, g, acc, t_rx) -> None:
        a.records += t.size
        try:
            res = a.ekf.process_batch(t, g, acc, states=True)
            for i, exc in res.refused:
                a.refused_records += 1
                self.warn(logging.INFO, "record", "agent %s: IMU sample at t = %r refused: %s",
                          a.name, float(t[i]), exc)  # fmt: skip
            for state in res.states:
                if state is not None:
                    self._pose_out(a, state, t_rx)
        except LumenposeError as exc:
            a.refused_records += t.size
            self.warn(logging.INFO, "record", "agent %s: IMU batch refused: %s", a.name, exc)
        except Exception as exc:  # noqa: BLE001 - one agent's failure is not the node's
            self._failed(a, exc)

    def _release_held(self, a: Agent, held_before_s: float) -> None:
        """Fuse the records held for the IMU since before ``held_before_s`` (wall time: how
        long the node has waited, not how long a backlog has)."""
        held = a.held
        while held and held[0][2] < held_before_s:
            self._fuse(a, *held.popleft()[:2])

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

    def _plausible(self, a: Agent, records) -> list:
        """The records whose times ``a``'s clock finds plausible; the others are refused and
        counted. A time base the clock takes (a publisher's clock that started again with no
        new session) restarts the agent first."""
        out = []
        for r in records:
            why = a.clock.check(r.t_s)
            if why is not None:
                a.refused_records += 1
                self.warn(logging.WARNING, "clock", "agent %s: record at t = %r refused: %s",
                          a.name, r.t_s, why)  # fmt: skip
                continue
            if a.clock.rebased:
                out.clear()  # the old time base's, not yet fused: dropped with it
                self._new_time_base(a, "clock")
            out.append(r)
        return out

    def _new_time_base(self, a: Agent, cause: str) -> None:
        """``a``'s clock started again: forget what ran on the old one, restart its
        estimator (the start-up graph: no pose until it has converged)."""
        a.time_bases[cause] += 1
        a.window = ReorderWindow(self.reorder_s)
        a.pending.clear()
        a.held.clear()
        a.last_pose_t_s = -np.inf
        if cause != "clock":
            a.clock = _clock()
        if a.ekf is not None:
            self._restart_agent(a)
        log.warning("agent %s: new time base (%s); estimator restarted", a.name, cause)

    def _on_map(self, a: Agent, k: str, doc) -> None:
        """An anchor map for ``a``: the first valid one starts its estimator (pinned); one
        that differs from the map it runs on is refused and counted. The same map with a
        new ``session`` is the publisher started again: a new time base, whether or not its
        clock went on (across the outage in fast flight, the EKF's IMU-gap model is too
        optimistic: 65-620 mm off after 0.3 s at 2 m/s and 200 deg/s, inside its sigma)."""
        h = map_hash(doc)
        if a.map_hash is not None:
            if h != a.map_hash:
                a.map_conflicts += 1
                self.warn(logging.WARNING, "map conflict",
                          "agent %s: a different anchor map (%s, runs on %s) refused",
                          a.name, h, a.map_hash)  # fmt: skip
                return
            session = doc.get("session")
            if session is not None and session != a.session:
                if a.session is not None:  # (the first one begins nothing)
                    self._new_time_base(a, "session")
                a.session = session
            return
        try:
            a.session = doc.get("session")
            self._start(a, self.settings.config(doc, name=a.name), h)
        except Exception as exc:  # noqa: BLE001 - a malformed map, or one no estimator takes
            a.refused_payloads += 1
            a.ekf = a.smoother = None
            a.map_hash = None
            self.warn(logging.WARNING, "map", "refused anchor map on %s: %s: %s",
                      k, type(exc).__name__, exc)  # fmt: skip

    def _new_estimator(self, a: Agent, cfg: FusionConfig) -> None:
        # not converged; the first pose sees a new start (start_seen) and resets the rest
        a.converged, a.start_seen = False, (np.nan, 0)
        if self.estimator == "fixed_lag":
            # the node's window already puts records in time order: a second one inside
            # the smoother would only delay its poses
            a.smoother = FixedLagEstimator(replace(cfg, reorder_s=0.0), record_online=True)
            a.ekf = a.smoother.ekf
        else:
            a.ekf = EkfEstimator(cfg)
            # a late record is replayed while the agent's budget lasts (REPLAYED_RECORDS_PER_S)
            a.ekf.replay_gate = lambda _record, n, a=a: a.replay_budget.take(n)

    def _start(self, a: Agent, cfg: FusionConfig, h: str) -> None:
        a.map_hash = h
        self._new_estimator(a, cfg)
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
                self._merge(a, due, t)
        self._publish_poses(batch=False)

    def _fuse(self, a: Agent, record, t_rx) -> None:
        a.records += 1
        try:
            if a.smoother is not None:
                self._fuse_smoother(a, record)
                return
            a.ekf.process(record)
            if not a.ekf.initialized:
                return
            if type(record) is not ImuSample:  # an update: its covariance checked
                _check_covariance(a.ekf.P)
                return
            # the pose is the EKF's newest state, stamped with its own time: after a late
            # sample (re-fused by a replay) that is a newer epoch's, not the sample's
            if a.ekf.t_now_s > a.last_pose_t_s:
                self._pose_out(a, a.ekf.state_now(), t_rx)
        except LumenposeError as exc:
            a.refused_records += 1
            self.warn(logging.INFO, "record", "agent %s: record refused: %s", a.name, exc)
        except Exception as exc:  # noqa: BLE001 - one agent's failure is not the node's
            self._failed(a, exc)

    def _pose_out(self, a: Agent, state: StateNow, t_rx) -> None:
        """The pose of ``state`` to publish, if its time moves on and it is publishable."""
        if not state.t_s > a.last_pose_t_s:
            return
        a.last_pose_t_s = state.t_s
        flags = self._publishable(a, state.t_s, state.position_sigma_m)
        if flags is None:
            return
        pose = pose_msg(state, flags)
        if not math.isfinite(pose.p_m.sum() + pose.cov.sum()):  # a NaN or inf anywhere
            raise FloatingPointError("the state is not finite")
        self._out.append((a, pose, t_rx))

    def _failed(self, a: Agent, exc: Exception) -> None:
        a.estimator_failures += 1
        self.warn(logging.WARNING, "estimator", "agent %s: estimator failed (%s: %s), "
                  "restarted", a.name, type(exc).__name__, exc)  # fmt: skip
        self._restart_agent(a)

    def _publishable(self, a: Agent, t_s: float, sigma_m: float) -> int | None:
        """The flags to publish the pose at ``t_s`` with (``sigma_m``: its position sigma,
        the root of the covariance's trace), or None to withhold it (counted): nothing
        after a (re)start until the sigma is under ``converged_m``, the filter has fused
        CONSISTENT_READINGS since, the newest accepted, its noise scale below its bound
        (:meth:`_consistent`), and its gate rejects at most CONVERGE_REJECTS of the readings
        of the last GATE_WINDOW_S; nothing while the sigma is over ``lost_m``; ``DEGRADED``
        in between or while the gate rejects more than DEGRADED_REJECTS, ``NEW_TRACK`` for
        the first ``NEW_TRACK_S`` of a track."""
        c = a.ekf.counters
        if a.ekf.x.t_started_s != a.start_seen[0]:  # a (re)start, the filter's own included
            a.start_seen = (a.ekf.x.t_started_s, c.readings_fused)
            a.converged, a.track_t0_s = False, -np.inf
            a.gate_window.clear()
        w = a.gate_window
        w.append((t_s, c.readings_fused, c.gate_rejects))
        while w[0][0] < t_s - GATE_WINDOW_S:
            w.popleft()
        gated = (w[-1][1] - w[0][1]) + (w[-1][2] - w[0][2])
        rejected = (w[-1][2] - w[0][2]) / gated if gated else 0.0
        if not a.converged and sigma_m <= self.converged_m and self._consistent(a):
            a.converged = rejected <= CONVERGE_REJECTS
            if a.converged and a.track_t0_s == -np.inf:
                a.track_t0_s = t_s
        elif a.converged and sigma_m > (
            a.ekf.config.lost_sigma_m if self.lost_m is None else self.lost_m
        ):
            a.converged = False
        if not a.converged:
            a.withheld += 1
            return None
        degraded = sigma_m > self.converged_m or rejected > DEGRADED_REJECTS
        flags = codec.DEGRADED if degraded else 0
        return flags | (codec.NEW_TRACK if t_s < a.track_t0_s + NEW_TRACK_S else 0)

    @staticmethod
    def _consistent(a: Agent) -> bool:
        """Whether ``a``'s filter has fused CONSISTENT_READINGS readings since its newest
        (re)start (``a.start_seen``), accepted the newest one it gated, and explains its
        innovations with a noise scale below its bound (at the bound the state is wrong:
        everything passes a gate that wide)."""
        ekf = a.ekf
        fused = ekf.counters.readings_fused - a.start_seen[1]
        bound = ekf.config.noise_scale_max
        explained = all(v < bound for v in ekf.noise_scales.values())
        return fused >= CONSISTENT_READINGS and ekf.x.consecutive_rejects == 0 and explained

    def _restart_agent(self, a: Agent) -> None:
        """A fresh estimator for ``a`` on its configuration: the start-up graph again."""
        self._new_estimator(a, a.ekf.config)

    def _fuse_smoother(self, a: Agent, record) -> None:
        """The fixed-lag smoother: the newest state's estimate on ``pose/smoothed``."""
        sm = a.smoother
        n_before = len(sm.online)
        try:
            sm.process(record)
        except RuntimeError as exc:  # GTSAM's: the smoother restarts from its EKF
            a.refused_records += 1
            self.warn(logging.WARNING, "smoother", "agent %s: smoother failed on a record: %s",
                      a.name, exc)  # fmt: skip
            return
        o = sm.online
        for k in range(n_before, len(o)):
            smoothed = codec.PoseMsg(
                o.t_s[k], o.p_m[k], quat_wxyz(o.R[k]), np.zeros(3), _ZERO6, codec.SMOOTHED
            )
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
            if self.ros2 is not None:  # after lumenpose's own: its latency is the node's
                self.ros2.publish(a.name, pose)
        for a, poses in by_agent.values():
            msg = codec.PoseBatch(tuple(poses)) if len(poses) > 1 else poses[0]
            self._pub(a, "pose", codec.POSE).put(codec.encode(msg))

    # -- status ----------------------------------------------------------------------------
    def status(self, a: Agent, now: float, latency_ms: dict) -> dict:
        """The agent's status document (and the rates since the last one); ``latency_ms``:
        the node's latency statistics (:meth:`_latency_ms`), the same for every agent."""
        c = a.ekf.counters
        counts = (a.received, c.imu, sum(c.optical.values()))  # rates: received, IMU, optical
        t_prev, prev = a.rate_base or (now, counts)
        dt = now - t_prev
        rates = [(x - y) / dt if dt > 0 else None for x, y in zip(counts, prev, strict=True)]
        a.rate_base = (now, counts)
        traj = a.ekf.trajectory()
        doc = {
            "agent": a.name,
            "records": a.records,
            "received": a.received,
            "refused_payloads": a.refused_payloads + self._door[a.name],
            "refused_records": a.refused_records,
            "estimator_failures": a.estimator_failures,
            "map_hash": a.map_hash,
            "map_conflicts": a.map_conflicts,
            "session": a.session,
            "time_bases": dict(a.time_bases),
            "converged": a.converged,
            "withheld_poses": a.withheld,
            "imu_out_of_range": c.out_of_range,
            "imu": c.imu,
            **{k: c.optical[k] for k in registry.names()},
            "readings_fused": c.readings_fused,
            "gate_rejects": c.gate_rejects,
            "replays": c.replays,
            "replays_skipped": c.replays_skipped,
            "resets": c.resets,
            "late_refused": c.late_refused,
            "imu_shed": a.imu_shed,
            "optical_shed": a.optical_shed,
            #: per anchor: [accepted, rejected] by the gate so far (lumenpose view)
            "anchor_gate": {
                str(k[1]): [st.accepted, st.rejected] for k, st in a.ekf.status.items()
            },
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
            # detections that made no state: before its start, or none of its models'
            doc["detections_without_state"] = a.smoother.report.left_out
        return doc

    def _latency_ms(self) -> dict:
        lat = np.array(self.latency) * 1e3
        return {
            "latency_ms_median": float(np.median(lat)) if lat.size else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
        }

    def node_status(self) -> dict:
        """The node's own status: its agents, and what it refused outside any agent."""
        waiting = [a for a in self.agents.values() if a.ekf is None]
        return {
            "role": "fuse" if self.estimator == "ekf" else "fuse/fixed_lag",
            "pid": os.getpid(),
            "up_s": time.monotonic() - self.started_s,
            "agents": len(self.agents),
            "agents_without_map": len(waiting),
            "records_without_map": sum(len(a.pending) for a in waiting),
            "max_agents": self.max_agents,
            "queued": self.pending(),
            "refused_other_agents": self._door[""],  # names beyond max_agents
            "log_lines_held": sum(self.warn.held.values()),
            **{k: self.counts[k] for k in NODE_COUNTS},
        }

    def expire_idle(self, now: float) -> None:
        """Forget the agents that sent nothing for ``idle_s`` (their publishers too)."""
        for name, a in list(self.agents.items()):
            if now - a.last_rx_s > self.idle_s:
                for p in a.pubs.values():
                    p.undeclare()
                del self.agents[name]
                self.counts["agents_expired"] += 1
                log.info("agent %s: idle for %g s, forgotten", name, self.idle_s)

    def publish_status(self) -> None:
        now, latency_ms = time.monotonic(), self._latency_ms()  # once, not per agent
        with self._door_lock:
            door = sum(self._door.values())
        if door > self._door_logged:
            log.warning("%d payloads that are no lumenpose message refused in the last second",
                        door - self._door_logged)  # fmt: skip
            self._door_logged = door
        self.expire_idle(now)
        for a in self.agents.values():
            if a.ekf is None:
                continue
            kind = "status" if a.smoother is None else "status/smoothed"
            doc = self.status(a, now, latency_ms)
            self._pub(a, kind, codec.STATUS).put(codec.encode_json(codec.STATUS, doc))
        if self._node_pub is None:
            self._node_pub = reliable_publisher(
                self.s, f"{node_key(self.prefix, 'fuse', os.getpid())}/status", codec.STATUS
            )
        self._node_pub.put(codec.encode_json(codec.STATUS, self.node_status()))


def published_poses(records, doc: dict, estimator: str = "ekf", **node_kwargs) -> list:
    """The poses a ``lumenpose fuse --estimator ESTIMATOR`` node publishes for one agent of
    map ``doc`` (:func:`~.anchors.map_doc`) whose records (in time order) each arrive
    after the node has handled the one before (a node keeping up, as a live one does): the
    node itself (``node_kwargs``: :class:`FusionNode`'s, default settings without), on a
    session of its own on loopback, its :class:`~.codec.PoseMsg` read back off the wire
    (``pose``, or ``pose/smoothed`` for the fixed-lag smoother)."""
    from .publisher import key_of
    from .session import OWN_PORT, open_session

    prefix = "published" + os.urandom(4).hex()
    kind = "pose" if estimator == "ekf" else "pose/smoothed"
    got: list[bytes] = []
    done = threading.Event()

    def on_pose(sample) -> None:  # every key under pose/: this kind's poses, then the end
        if str(sample.key_expr).endswith("/end"):
            done.set()
        elif str(sample.key_expr) == key(prefix, "a", kind):
            got.append(sample.payload.to_bytes())

    with open_session(listen=[OWN_PORT]) as s:
        s.declare_subscriber(f"{prefix}/a/pose/**", on_pose)
        node = FusionNode(s, prefix, estimator=estimator, **node_kwargs)
        node.q.put((key(prefix, "a", "anchors"), codec.encode_json(codec.ANCHORS, doc), None))
        for r in records:
            node.q.put((key(prefix, "a", key_of(r)), codec.encode(r), None))
            while node.step(0.0):
                pass
        node.flush()
        s.put(f"{prefix}/a/pose/end", b"")
        if not done.wait(30.0):
            raise RuntimeError("the node's poses did not come back within 30 s")
    return [p for m in got for p in codec.poses_of(codec.decode(m))]


def warm_up_estimators() -> float:
    """Run the EKF briefly on a simulated CCD, PSD and Lighthouse hover (the last with
    instantaneous IMU samples), fed as the node feeds it, so that its compiled kernels are
    loaded (or, on a fresh install, compiled: seconds) before the first record arrives
    instead of stalling it. Returns the seconds it took."""
    t0 = time.perf_counter()
    for sensor in MAIN_SENSORS:
        semantics = INSTANTANEOUS if sensor == "lighthouse" else INTERVAL_AVERAGE
        sc = simulate(preset("hover", sensor, 0.5, imu_semantics=semantics), 0)
        ekf = EkfEstimator(FusionConfig.from_scenario(sc))
        batcher = codec.ImuBatcher(10)  # as a node gets them: IMU batches, detections
        for m in [m for r in sc.records for m in batcher.add(r)] + batcher.flush():
            m = codec.decode(codec.encode(m))
            try:
                if isinstance(m, codec.ImuBatch):
                    ekf.process_batch(*m.arrays(), states=True)
                else:
                    ekf.process(m)
            except LumenposeError:
                pass  # a record the start-up refuses: not what this is about
        pose_msg(ekf.state_now())
    adaptive.compile_kernels()  # a 0.5 s hover may end before the noise split's first look
    return time.perf_counter() - t0


def run_fusion_node(args) -> int:
    stop = stop_event()
    if getattr(args, "nice", 0):  # >= 0: the parser's type
        os.nice(args.nice)
    settings = Settings.load(args.config, args.calibration)  # bad files: exit 2 at once
    anchors = load_map(args.anchors) if args.anchors else None
    if settings.agent is not None:  # the site's agent: the map every agent runs on
        if anchors is not None:
            raise ConfigError(f"fuse: --anchors {args.anchors} and [agent] in --config "
                              f"{args.config}: give one map")  # fmt: skip
        anchors = settings.agent
    if anchors is not None:
        settings.config(anchors)  # a map the calibration does not fit: refused now, exit 2
    log.info("estimator kernels ready in %.2f s", warm_up_estimators())
    # what is alive now (gtsam, numba, scipy: ~160 000 objects) lives as long as the node:
    # frozen, the collector's full passes skip it (each one a latency spike)
    gc.collect()
    gc.freeze()
    with session_from_args(args) as s:
        ros2 = None
        if args.ros2:
            from .ros2 import Ros2Output, RosNode

            ros2 = Ros2Output(RosNode(s, domain_id=args.ros_domain), args.frame_id,
                              args.child_frame)  # fmt: skip
        node = FusionNode(
            s,
            args.prefix,
            args.agent,
            reorder_s=None if args.reorder_ms is None else args.reorder_ms * 1e-3,
            estimator=args.estimator,
            anchors=anchors,
            max_agents=args.max_agents,
            idle_s=args.idle_s,
            converged_m=args.converged_mm * 1e-3,
            lost_m=None if args.lost_mm is None else args.lost_mm * 1e-3,
            ros2=ros2,
            settings=settings,
        )
        token = announce_ready(s, args.prefix, "fuse")  # noqa: F841 - alive while we run
        next_status = time.monotonic() + 1.0
        deadline = time.monotonic() + args.max_s if args.max_s else None
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            node.step()
            budget = time.monotonic() + 0.05  # status stays on time under a backlog
            while node.pending() and time.monotonic() < budget:  # no queue.Empty raised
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
