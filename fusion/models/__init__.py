"""Measurement models, one module each; written once, used by the EKF and the GTSAM factors.

- :mod:`~lumenpose.fusion.models.base`: what a model gives the estimators (:class:`EkfRows`,
  factors) and the registry :func:`models_for` they dispatch through.
- :mod:`~lumenpose.fusion.models.chain`: a world anchor in the sensor frame, its Jacobians.
- :mod:`~lumenpose.fusion.models.ccd_reading`: one CCD unit's reading of one anchor.
- :mod:`~lumenpose.fusion.models.psd_impact`: one emitter's impact point on the PSD.
"""

from .base import EkfRows, models_for

__all__ = ["EkfRows", "models_for"]
