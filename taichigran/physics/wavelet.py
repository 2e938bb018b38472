"""The source wavelet (paper Section 3.1): a Ricker force of centre frequency f (Hz) and delay (s)."""
from __future__ import annotations

import numpy as np


def ricker(t, frequency: float, delay: float):
    """Ricker wavelet r(t) = (1 - 2 a) exp(-a), a = (pi f (t - delay))^2 (dimensionless, peak 1)."""
    a = (np.pi * frequency * (np.asarray(t) - delay)) ** 2
    return (1 - 2 * a) * np.exp(-a)
