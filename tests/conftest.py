"""Shared helpers: small scenes built in code (SI units), run on Taichi's CPU arch."""
import copy
import os
from pathlib import Path

import numpy as np
import pytest
import taichi as ti

from taichigran.config import scene as scene_mod
from taichigran.simulation import kernels
from taichigran.simulation.solver import Solver


def pytest_configure(config):
    """Each pytest-xdist worker, and the processes its tests start, keeps a Taichi kernel cache of its own
    (kept between runs): Taichi locks its cache while it saves it and, when another process holds the
    lock for 0.2 s, gives up with a warning on stderr, which a test reading a subprocess's stderr sees."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker and "TI_OFFLINE_CACHE_FILE_PATH" not in os.environ:
        os.environ["TI_OFFLINE_CACHE_FILE_PATH"] = str(Path.home() / ".cache" / "taichi" / f"ticache-tests-{worker}")


BASE = {
    "name": "test",
    "packing": {"width": 12.0e-3, "height": 8.0e-3},
    "boundary": {"kind": "rigid"},
    "source": {"frequency": 400e3, "position": [6.0e-3, 4.0e-3]},
    "receivers": [{"position": [9.0e-3, 4.0e-3]}],
    "run": {"duration": 20e-6, "arch": "cpu"},
    "output": {"frame_interval": 0.0},
}

# a small random glass packing compressed to 1 MPa (tests of the hertz law, linearised or not)
GLASS = {"preset": "glass", "contact_law": "hertz"}
GLASS_RANDOM = {"packing": {"kind": "random", "width": 8e-3, "height": 6e-3, "radius_spread": 0.1, "pressure": 1e6},
                "source": {"position": [4e-3, 3e-3], "frequency": 100e3},
                "receivers": [{"position": [6e-3, 3e-3]}], "run": {"duration": 30e-6, "arch": "cpu"}}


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


def solver_from(model, scene, u, theta, v=None, omega=None, steps=1, strips=False):
    """A Solver of `model` at half its critical step with state buffer 0 at u [N, 2], theta [N] (and
    v, omega when given); its launches fused (a GPU's), or `strips` (the CPU's)."""
    solver = Solver(model, scene.source, dt=0.5 * 2 / model.omega_max(), steps=steps, fused=not strips)
    solver.state.u.from_numpy(np.stack([u, np.zeros_like(u)]))
    solver.state.theta.from_numpy(np.stack([theta, np.zeros_like(theta)]))
    if v is not None:
        solver.state.v.from_numpy(v)
        solver.state.omega.from_numpy(omega)
    return solver


TINY_SCENE = """
name = '{name}'
[packing]
width = 6e-3
height = 4e-3
[boundary]
kind = "rigid"
[source]
position = [3e-3, 2e-3]
[[receivers]]
position = [5e-3, 2e-3]
[run]
duration = 4e-6
[output]
frame_interval = 1e-6
"""


def scene_file(folder, name="tiny"):
    """A scene file of a few dozen grains named `name` (4 us, frames every 1 us) in `folder`."""
    path = folder / f"{name.replace('/', '_').strip('.') or 'dot'}.toml"
    path.write_text(TINY_SCENE.format(name=name))
    return path
