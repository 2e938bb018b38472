"""Bundled scene files (TOML, SI units); resolved by bare name, e.g. ``rigid.toml``."""
