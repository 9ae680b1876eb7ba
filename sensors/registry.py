"""The sensor kinds: each kind's physical side described once, and read by every layer.

A kind is one module that calls :func:`register` when imported (as a Crazyflie
``mm_*.c`` file is one measurement): its record type, its wire body (the codec adds the
header), the key its records travel on, the section of the anchor map that describes it,
its simulator hook. The codec, the topics, the node, the publishers, the recorder,
``smooth`` and the CLI iterate :func:`kinds` and name no kind. The estimator side of a
kind (its EKF rows, its GTSAM factor, how the filter starts from it) registers in
:mod:`lumenpose.fusion.models.registry`, keyed by the same :attr:`SensorKind.name`.

Where the kinds come from: the package's own modules (:data:`BUILTIN`, the one line that
lists a kind), then every module of the ``lumenpose.sensors`` entry-point group, in every
process, the first time any layer asks (:func:`kinds`). A plugin module registers its
physical side here and, if it has one, its estimator side there::

    [project.entry-points."lumenpose.sensors"]
    altimeter = "my_package.altimeter"

This module imports no kind: it loads them by name.
"""

from __future__ import annotations

import importlib
import logging
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

from .errors import InputError

log = logging.getLogger(__name__)

#: the package's kinds (the modules that register them)
BUILTIN = (
    "lumenpose.sensors.lccd",
    "lumenpose.sensors.psd",
    "lumenpose.sensors.lighthouse",
    "lumenpose.sensors.uwb",
)
ENTRY_POINT_GROUP = "lumenpose.sensors"


@dataclass(frozen=True)
class SensorKind:
    """One sensor kind's physical side.

    - ``name``: the key its records travel on (``<prefix>/<agent>/<name>``), its count in
      a node's status, its ``kind`` in an agent document's ``sensors`` and in a log;
    - ``record_type``: the record it produces (``t_s``: the time of the measurement, s);
    - ``wire_id``: its message type on the wire (1 byte; unique; the codec owns 1-11 but
      the built-in kinds' ids 2, 3, 11); ``wire_name``: the encoding's schema name;
    - ``encode(record) -> bytes``: the record's body; ``decode(body) -> record``: a body
      back, ``InputError`` (or ``ValueError``, ``struct.error``) naming what is wrong;
    - ``spec_from_doc(section) -> spec``, ``spec_doc(spec) -> section``: the kind's own
      description (its anchors, its model) as a sensor's ``spec`` table in a configuration
      or an anchor map (``docs/configuration.md``), ``ValueError`` / ``KeyError`` on a
      malformed one, ``section`` None for the kind's default; None: the kind has no spec;
    - ``simulate(trajectory, setup, rng, duration_s) -> list[record]``: its readings along
      a :class:`lumenpose.sensors.trajectory.Trajectory`, the sensor installed as
      ``setup`` (a :class:`lumenpose.sensors.agent.SensorSetup`: spec, mounting; None: no
      simulator);
      ``default_spec(center_m) -> spec``: an installation about a room's centre (m) for
      a simulated agent (``lumenpose simulate --with-sensor NAME``);
    - ``exact(record, scenario, R, p) -> record``: the record with its values as the
      scenario's sensor would read them, noise-free, at body pose ``(R, p)`` (the
      evaluation's filtering bound: :func:`lumenpose.fusion.evaluation.filtering_bound`);
    - ``summary``: one line for ``lumenpose info`` and the docs.
    """

    name: str
    record_type: type
    wire_id: int
    encode: Callable[[Any], bytes]
    decode: Callable[[memoryview], Any]
    wire_name: str = ""
    spec_from_doc: Callable[[Any], Any] | None = None
    spec_doc: Callable[[Any], dict] | None = None
    simulate: Callable[..., list] | None = None
    default_spec: Callable[[Any], Any] | None = None
    exact: Callable[..., Any] | None = None
    summary: str = ""

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name or "*" in self.name:
            raise InputError(f"sensor kind name must be a word without '/' or '*': {self.name!r}")
        if not 1 <= int(self.wire_id) <= 255:
            raise InputError(f"sensor kind {self.name}: wire_id must be 1..255")
        if not self.wire_name:
            object.__setattr__(self, "wire_name", self.name)


_kinds: dict[str, SensorKind] = {}
_by_type: dict[type, SensorKind] = {}
_by_wire: dict[int, SensorKind] = {}
_loaded = False
_loading = False  # a plugin being imported asks for the kinds: it sees those loaded so far
_lock = threading.RLock()


def register(kind: SensorKind) -> SensorKind:
    """Add ``kind``; ``InputError`` if its name, record type or wire id is taken by another
    kind (registering the same kind again, as a re-import does, is a no-op)."""
    with _lock:
        old = _kinds.get(kind.name)
        if old is not None and old.record_type.__qualname__ == kind.record_type.__qualname__:
            _forget(old)  # a module imported again (importlib.reload): its new objects
        for taken, what in ((_kinds.get(kind.name), "name"),
                            (_by_type.get(kind.record_type), "record type"),
                            (_by_wire.get(kind.wire_id), "wire id")):  # fmt: skip
            if taken is not None:
                raise InputError(
                    f"sensor kind {kind.name!r}: its {what} is taken by kind {taken.name!r}"
                )
        _kinds[kind.name] = kind
        _by_type[kind.record_type] = kind
        _by_wire[kind.wire_id] = kind
    return kind


def _forget(kind: SensorKind) -> None:
    _kinds.pop(kind.name, None)
    _by_type.pop(kind.record_type, None)
    _by_wire.pop(kind.wire_id, None)


def load() -> None:
    """Import the built-in kinds and the entry-point group's modules (once per process;
    a plugin that fails to import is logged and left out, the others load)."""
    global _loaded, _loading
    if _loaded:
        return
    with _lock:
        if _loaded or _loading:
            return
        _loading = True
        for name in BUILTIN:
            importlib.import_module(name)
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            try:
                ep.load()
            except Exception as exc:  # noqa: BLE001 - a broken plugin must not stop the rest
                log.error("sensor plugin %s (%s) failed to load: %s", ep.name, ep.value, exc)
        _loaded, _loading = True, False


def kinds() -> tuple[SensorKind, ...]:
    """Every registered kind, in the order of their wire ids (the start-up tries their
    snapshots in it: CCD, PSD, Lighthouse, then the others)."""
    load()
    return tuple(sorted(_kinds.values(), key=lambda k: k.wire_id))


def names() -> tuple[str, ...]:
    return tuple(k.name for k in kinds())


def record_types() -> tuple[type, ...]:
    return tuple(k.record_type for k in kinds())


def get(name: str) -> SensorKind:
    """The kind called ``name``; ``InputError`` listing the known ones otherwise."""
    load()
    try:
        return _kinds[name]
    except KeyError:
        raise InputError(f"unknown sensor kind {name!r} (known: {', '.join(names())})") from None


def of_record(record) -> SensorKind | None:
    """The kind of a record (None: an IMU sample or not a sensor record)."""
    load()
    return _by_type.get(type(record))


def of_type(record_type: type) -> SensorKind | None:
    load()
    return _by_type.get(record_type)


def of_wire(wire_id: int) -> SensorKind | None:
    load()
    return _by_wire.get(wire_id)


def spec_from_doc(name: str, section, where: str = "") -> Any:
    """The ``name`` kind's spec from its section of a configuration (``InputError`` naming
    ``where`` on an unknown kind or a bad section); without a section (None), the kind's
    default one if it has one (the papers' CCD unit and PSD camera)."""
    kind = get(name)
    at = f"{where}: " if where else ""
    if kind.spec_from_doc is None:
        if section is None:
            return None
        raise InputError(f"{at}the {name} kind takes no spec")
    try:
        spec = kind.spec_from_doc(section)
    except KeyError as exc:
        raise InputError(f"{at}missing field {exc}") from None
    except (ValueError, TypeError, InputError) as exc:
        raise InputError(f"{at}{exc}") from None
    return spec


def spec_doc(name: str, spec) -> dict | None:
    """The inverse of :func:`spec_from_doc` (None: the kind writes no section)."""
    kind = get(name)
    if spec is None or kind.spec_doc is None:
        return None
    return kind.spec_doc(spec)


def simulate(setups: Iterable, trajectory, rng, duration_s: float) -> list:
    """The readings of every :class:`~lumenpose.sensors.agent.SensorSetup` in ``setups``
    along ``trajectory``, each by its kind's hook at its mounting (unsorted)."""
    out: list = []
    for setup in setups:
        kind = get(setup.kind)
        if kind.simulate is None:
            raise InputError(f"the {setup.kind} kind has no simulator")
        out += kind.simulate(trajectory, setup, rng, duration_s)
    return out


def default_setups(names_: Iterable[str], center_m) -> tuple:
    """A :class:`~lumenpose.sensors.agent.SensorSetup` per name: the kind's default
    installation about ``center_m``, mounted at the body's origin (a simulated agent)."""
    from .agent import SensorSetup

    out = []
    for name in names_:
        kind = get(name)
        if kind.default_spec is None or kind.simulate is None:
            raise InputError(f"the {name} kind cannot be simulated beside another sensor")
        out.append(SensorSetup(name, kind.default_spec(center_m)))
    return tuple(out)


def simulated() -> tuple[str, ...]:
    """The kinds that can be simulated beside an agent's main sensor."""
    return tuple(k.name for k in kinds() if k.simulate is not None and k.default_spec)


def describe() -> Iterable[str]:
    """One line per kind: name, wire id, record type, summary."""
    for k in kinds():
        yield f"{k.name:<12} wire {k.wire_id:<3} {k.record_type.__name__:<18} {k.summary}"
