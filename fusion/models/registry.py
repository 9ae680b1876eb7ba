"""The estimator side of each sensor kind, keyed by the kind's name.

A model module (one per kind: prediction, Jacobians, EKF rows, GTSAM factor, snapshot)
decorates its :class:`~lumenpose.fusion.models.base.MeasurementModel` subclass with
:func:`register`; the EKF, the graphs and the start-up iterate :func:`model_classes` (via
``models_for``) and name no kind. The package's models are listed in :data:`BUILTIN`; a
plugin's register when its ``lumenpose.sensors`` entry point loads
(:func:`lumenpose.sensors.registry.load`). This module imports no model: it loads them by
name.
"""

from __future__ import annotations

import importlib
import threading
from typing import TYPE_CHECKING

from lumenpose.sensors import registry as sensor_registry
from lumenpose.sensors.errors import InputError

if TYPE_CHECKING:
    from .base import MeasurementModel

    Model = type[MeasurementModel]

BUILTIN = (
    "lumenpose.fusion.models.ccd_reading",
    "lumenpose.fusion.models.psd_impact",
    "lumenpose.fusion.models.lighthouse_sweep",
    "lumenpose.fusion.models.uwb_range",
)

_models: dict[str, Model] = {}
_loaded = False
_lock = threading.RLock()


def register(cls: Model) -> Model:
    """Class decorator: ``cls`` is the estimator model of sensor kind ``cls.kind``, whose
    physical side (record type) must be registered and match ``cls.record_type``."""
    kind = sensor_registry.get(cls.kind)
    if kind.record_type is not cls.record_type:
        raise InputError(
            f"model {cls.__name__}: record type {cls.record_type.__name__} is not the "
            f"{cls.kind} kind's {kind.record_type.__name__}"
        )
    with _lock:
        _models[cls.kind] = cls
    return cls


def load() -> None:
    global _loaded
    if _loaded:
        return
    with _lock:
        if _loaded:
            return
        sensor_registry.load()  # the physical side first; plugins register both sides
        for name in BUILTIN:
            importlib.import_module(name)
        _loaded = True


def model_classes() -> tuple[Model, ...]:
    """The registered models, in the sensor registry's order (the start-up tries their
    snapshots in it)."""
    load()
    return tuple(_models[n] for n in sensor_registry.names() if n in _models)
