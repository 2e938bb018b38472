"""Shared helpers: small scenes built in code (SI units), run on Taichi's CPU arch."""
import copy

import numpy as np
import pytest
import taichi as ti

from taichigran.config import scene as scene_mod
from taichigran.simulation import kernels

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


def pass_forces_and_stiffness(solver, model, u, theta):
    """(got, x): the fused pass's forces and torques [2N + N] of the solver's state buffer 0, and the
    state x = [u, theta] they should equal -K x for (the model's stiffness matrix K)."""
    force, torque = ti.Vector.field(2, ti.f64, shape=model.n), ti.field(ti.f64, shape=model.n)
    kernels.forces(solver.scheme, solver.fields, solver.state, solver.record, 0, force, torque)
    return np.concatenate([force.to_numpy().reshape(-1), torque.to_numpy()]), np.concatenate([u.reshape(-1), theta])


@pytest.fixture
def scene_factory():
    return make_scene
