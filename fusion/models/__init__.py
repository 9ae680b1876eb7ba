"""Measurement models, one module each; written once, used by the EKF and the GTSAM factors.

- :mod:`fusion.models.chain`: a world anchor in the sensor frame and its Jacobians.
- :mod:`fusion.models.ccd_reading`: one CCD unit's reading of one anchor.
- :mod:`fusion.models.psd_impact`: one emitter's impact point on the PSD.
"""
