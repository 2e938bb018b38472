"""The scene's ``[fit]`` table: the options of the radiative-transfer fit, validated (SI units)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from taichigran.errors import UserError

MODELS = ("auto", "free", "box", "both")
VELOCITIES = ("auto", "eq10", "measured", "group", "fit")
ENVELOPES = ("kinetic", "quadrature")
# the velocity range searched when velocity = "fit", as fractions of Eq. 10's vP
FIT_VELOCITY_RANGE = (0.5, 1.2)
# window start after the front: this many source periods (the direct pulse) plus half the smoothing
PULSE_PERIODS = 1.5


@dataclass(frozen=True)
class FitConfig:
    """Options of a fit (the scene's ``[fit]`` table; the CLI flags override them).

    model: "auto" (free space for absorbing boundaries, both models for rigid or free walls), "free",
    "box", "both". velocity: "auto" | "eq10" | "measured" | "group" | "fit" or a speed in m/s.
    window: (t0, t1) s fitted, None for the default (front + 1.5 periods + half the smoothing, to the
    end of the record). smoothing: moving average in source periods (0: none). fit_absorption: fit
    intrinsic absorption b (1/s) too. envelope: "kinetic" (1/2 m |v|^2) or "quadrature" (Hilbert).
    bandpass: False, True (0.5-1.5 x the source frequency) or (low, high) Hz. sensitivity: compute
    the sensitivity table (window end, velocity, smoothing).
    """

    model: str = "auto"
    velocity: str | float = "auto"
    window: tuple | None = None
    smoothing: float = 3.0
    fit_absorption: bool = False
    envelope: str = "kinetic"
    bandpass: bool | tuple = False
    sensitivity: bool = True


_KEYS = {
    "model": "one of " + ", ".join(f'"{m}"' for m in MODELS),
    "velocity": "one of " + ", ".join(f'"{v}"' for v in VELOCITIES) + " or a speed in m/s",
    "window": "[t0, t1] in s with 0 <= t0 < t1",
    "smoothing": "a number of source periods >= 0",
    "fit_absorption": "true or false",
    "envelope": '"kinetic" or "quadrature"',
    "bandpass": "true, false or [low, high] in Hz",
    "sensitivity": "true or false",
}


def is_number(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def parse_fit_table(table: dict, where: str) -> FitConfig:
    """Validate a scene's ``[fit]`` table and return a FitConfig (frozen).

    Keys (all optional; None means the default): model, velocity, window, smoothing, fit_absorption,
    envelope, bandpass, sensitivity (see FitConfig). Unknown keys and wrong types raise UserError
    with one line naming `where` (the scene file), the key and what is allowed.
    """
    if table is None:
        return FitConfig()
    if not isinstance(table, dict):
        raise UserError(f"{where}: [fit] must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(_KEYS))
    if unknown:
        raise UserError(f"{where}: [fit] unknown key {unknown[0]!r}; allowed keys: {', '.join(_KEYS)}")
    out = {}

    def bad(key, value):
        return UserError(f"{where}: [fit] {key} = {value!r} is not allowed; want {_KEYS[key]}")

    for key, value in table.items():
        if value is None:
            continue
        if key == "model":
            if value not in MODELS:
                raise bad(key, value)
        elif key == "velocity":
            if is_number(value):
                if not value > 0:
                    raise bad(key, value)
                value = float(value)
            elif value not in VELOCITIES:
                raise bad(key, value)
        elif key == "window":
            if (not isinstance(value, (list, tuple)) or len(value) != 2 or not all(map(is_number, value))
                    or not 0 <= value[0] < value[1]):
                raise bad(key, value)
            value = (float(value[0]), float(value[1]))
        elif key == "smoothing":
            if not is_number(value) or value < 0:
                raise bad(key, value)
            value = float(value)
        elif key in ("fit_absorption", "sensitivity"):
            if not isinstance(value, bool):
                raise bad(key, value)
        elif key == "envelope":
            if value not in ENVELOPES:
                raise bad(key, value)
        elif key == "bandpass":
            if isinstance(value, bool):
                pass
            elif (isinstance(value, (list, tuple)) and len(value) == 2 and all(map(is_number, value))
                  and 0 < value[0] < value[1]):
                value = (float(value[0]), float(value[1]))
            else:
                raise bad(key, value)
        out[key] = value
    return FitConfig(**out)
