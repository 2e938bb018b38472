"""Shared helpers: small scenes built in code (SI units), run on Taichi's CPU arch."""
import copy

import pytest

from taichigran.config import scene as scene_mod

BASE = {
    "name": "test",
    "packing": {"width": 12.0e-3, "height": 8.0e-3},
    "boundary": {"kind": "rigid"},
    "source": {"frequency": 400e3, "position": [6.0e-3, 4.0e-3]},
    "receivers": [{"position": [9.0e-3, 4.0e-3]}],
    "run": {"duration": 20e-6, "arch": "cpu"},
    "output": {"frame_interval": 0.0},
}


def make_scene(**tables):
    """BASE with each given table updated (tables=dicts) or replaced (receivers=list)."""
    raw = copy.deepcopy(BASE)
    for name, value in tables.items():
        if isinstance(value, dict) and isinstance(raw.get(name), dict):
            raw[name].update(value)
        else:
            raw[name] = value
    return scene_mod.parse(raw, where="test.toml")


@pytest.fixture
def scene_factory():
    return make_scene
