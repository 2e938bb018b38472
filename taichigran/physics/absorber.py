"""Design rules of the graded damping layer (``[boundary] kind = "layer"``): how thick and how strongly
damped it is for a given source, from the plane-wave measurements (docs/absorption.md). NumPy only."""
from __future__ import annotations

import math

from taichigran.physics import lattice

# Defaults, from the plane-wave measurements (`python -m taichigran absorption`, docs/absorption.md):
# the layer is designed for the lowest frequency of a Ricker source's band, f0 / 4
# (2.5 % of the peak spectral energy density), where a mass-proportional layer reflects most (its
# reflection falls as (layer thickness / wavelength)^-2). With Table 1 grains and f0 = 400 kHz this
# gives 60 grains and gamma_max = 0.2 sqrt(Kn/m), which absorbs >= 99.99 % at normal incidence and
# >= 99.9 % up to 60 degrees over 100-600 kHz; 55 grains or gamma_max 0.25 miss the 60-degree goal.
LOW_FREQUENCY_FRACTION = 0.25   # the band's low end, as a fraction of the source frequency
GRAINS_PER_WAVELENGTH = 3.3     # thickness in long-wavelength P wavelengths at the low end
DAMPING_PER_OMEGA = 0.546       # gamma_max / (2 pi f_low)
MAX_DAMPING = 0.45              # cap of gamma_max / sqrt(Kn/m) for high source frequencies
MIN_GRAINS = 20                 # thinnest default layer
DEFAULT_DAMPING = 0.2           # gamma_max / sqrt(Kn/m) where no source frequency is known
DEFAULT_POWER = 2.0             # ramp exponent p (p = 3, 4 measured worse)


def defaults(frequency: float, diameter: float, k: float, m: float) -> tuple[int, float]:
    """Default (grains, gamma_max / sqrt(Kn/m)) of a layer for a source of centre `frequency` (Hz)."""
    f_low = LOW_FREQUENCY_FRACTION * frequency
    vp, _ = lattice.eq10_speeds(diameter, k, m)
    grains = max(MIN_GRAINS, int(round(GRAINS_PER_WAVELENGTH * vp / f_low / diameter)))
    damping = min(MAX_DAMPING, DAMPING_PER_OMEGA * 2 * math.pi * f_low / math.sqrt(k / m))
    return grains, round(damping, 4)


def resolve(boundary, frequency: float, material) -> tuple[int, float, float]:
    """(grains, gamma_max in sqrt(Kn/m), power) of a scene's layer, defaults filled."""
    m = lattice.disk_mass(material.diameter, material.density, material.thickness)
    grains, damping = defaults(frequency, material.diameter, material.normal_stiffness, m)
    if boundary.layer_grains is not None:
        grains = boundary.layer_grains
    if boundary.layer_damping is not None:
        damping = boundary.layer_damping
    return int(grains), float(damping), float(boundary.layer_power)
