"""The chi-square distribution with ``dof`` degrees of freedom, from ``scipy.special``.

The gates, the noise adaptation's consistency constants and the NEES bands need only its
quantile and density; ``scipy.stats`` would cost every process (a node, a CLI command, a
test worker) ~0.9 s of import for them.
"""

from __future__ import annotations

import numpy as np
from scipy import special


def ppf(q, dof):
    """The ``q`` quantile: ``P(m <= ppf(q, dof)) = q`` (``scipy.stats.chi2.ppf``)."""
    return 2.0 * special.gammaincinv(0.5 * dof, q)  # m/2 ~ Gamma(d/2)


def pdf(m, dof):
    """The density ``m^(d/2-1) e^(-m/2) / (2^(d/2) Gamma(d/2))`` (``scipy.stats.chi2.pdf``)."""
    m = np.asarray(m, dtype=float)
    h = 0.5 * dof
    return np.exp(special.xlogy(h - 1.0, m) - 0.5 * m - special.gammaln(h) - h * np.log(2.0))
