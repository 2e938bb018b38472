"""The one TOML validator: reading a file, and typed access to its tables with one-line errors.

Every configuration file (scene, ``[fit]`` table, sweep file) is read by ``read_toml`` and checked
through ``Table``: an unknown key, a wrong type or an impossible value raises ``UserError`` with one
line ``FILE: [TABLE] KEY: what is allowed, got VALUE`` (the value as TOML writes it, ``toml_value``),
never a traceback. ``parse_overrides`` turns
``--set TABLE.KEY=VALUE`` items into the dotted-key overrides that ``scene.load`` applies.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from taichigran.errors import UserError


def read_toml(path: Path) -> dict:
    """The TOML file `path` as a dict; UserError naming the file when it is not valid TOML or unreadable."""
    try:
        return tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not a valid TOML file ({err})") from None
    except UnicodeDecodeError as err:
        raise UserError(f"{path}: not a text file (TOML is UTF-8 text; byte {err.object[err.start]:#04x} at "
                        f"offset {err.start} is not)") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a folder, not a TOML file") from None
    except OSError as err:
        raise UserError(f"{path}: cannot be read ({err.strerror or err})") from None


def parse_overrides(items) -> dict:
    """`--set TABLE.KEY=VALUE` items to {"TABLE.KEY": value}, the value in TOML syntax (a bare word
    is taken as a string)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key.count(".") != 1:
            raise UserError(f"--set {item!r}: expected TABLE.KEY=VALUE, e.g. run.duration=2e-5")
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
    return out


def toml_value(value) -> str:
    """`value` as TOML writes it (true, "text", [1, 2], { a = 1 }, nan), for messages about a file."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)                      # a TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(map(toml_value, value)) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + " }"
    if hasattr(value, "isoformat"):                   # TOML dates and times
        return value.isoformat()
    return repr(value) if isinstance(value, float) else str(value)


def _is_number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


class Table:
    """Typed access to one TOML table, with messages that name the file and the key.

    raw: the table as read; where: the file; table: its name ("" for the top level); allowed: its
    keys. Each accessor returns `default` when the key is absent, else the checked value.
    """

    def __init__(self, raw: Any, where: str, table: str, allowed: tuple[str, ...]):
        self.where, self.table = where, table
        if not isinstance(raw, dict):
            self.fail("", f"must be a table, got {toml_value(raw)}")
        unknown = sorted(set(raw) - set(allowed))
        if unknown:
            self.fail(unknown[0], f"unknown key; allowed: {', '.join(allowed)}")
        self.raw = raw

    def fail(self, key: str, what: str):
        place = f"[{self.table}] {key}".strip() if self.table else key
        raise UserError(f"{self.where}: {place}: {what}")

    def number(self, key, default, *, positive=False, nonnegative=False, maximum=None):
        if key not in self.raw:
            return default
        value = self.raw[key]
        if not _is_number(value):
            self.fail(key, f"must be a finite number, got {toml_value(value)}")
        if positive and value <= 0:
            self.fail(key, f"must be > 0, got {toml_value(value)}")
        if nonnegative and value < 0:
            self.fail(key, f"must be >= 0, got {toml_value(value)}")
        if maximum is not None and value > maximum:
            self.fail(key, f"must be <= {maximum}, got {toml_value(value)}")
        return float(value)

    def integer(self, key, default, *, minimum=None):
        if key not in self.raw:
            return default
        value = self.raw[key]
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"must be an integer, got {toml_value(value)}")
        if minimum is not None and value < minimum:
            self.fail(key, f"must be >= {minimum}, got {toml_value(value)}")
        return value

    def boolean(self, key, default):
        if key not in self.raw:
            return default
        if not isinstance(self.raw[key], bool):
            self.fail(key, f"must be true or false, got {toml_value(self.raw[key])}")
        return self.raw[key]

    def choice(self, key, default, allowed):
        if key not in self.raw:
            return default
        value = self.raw[key]
        if value not in allowed:
            self.fail(key, f"must be one of {', '.join(allowed)}; got {toml_value(value)}")
        return value

    def string(self, key, default, *, what="a non-empty string"):
        if key not in self.raw:
            return default
        if not isinstance(self.raw[key], str) or not self.raw[key]:
            self.fail(key, f"must be {what}, got {toml_value(self.raw[key])}")
        return self.raw[key]

    def vector(self, key, default, *, unit=False):
        """A list [x, y] of two numbers; unit=True normalises it (the zero vector is refused)."""
        if key not in self.raw:
            return default
        value = self.raw[key]
        if not isinstance(value, list) or len(value) != 2 or not all(map(_is_number, value)):
            self.fail(key, f"must be a list of two numbers [x, y], got {toml_value(value)}")
        x, y = float(value[0]), float(value[1])
        if unit:
            norm = math.hypot(x, y)
            if norm == 0:
                self.fail(key, "must not be the zero vector")
            x, y = x / norm, y / norm
        return (x, y)
