"""Random Aerobat states for the tests (one helper instead of a copy per test file)."""

from __future__ import annotations

import mujoco
import numpy as np


def random_state(model, index, rng, *, joint_range: float = np.pi, speed: float = 1.0,
                 position: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(qpos, qvel): random position (if ``position``), unit quaternion, hinges in
    ±joint_range rad, and qvel ~ N(0, speed²) in every dof."""
    qpos = model.qpos0.copy()
    if position:
        qpos[0:3] = rng.normal(size=3)
    q = rng.normal(size=4)
    qpos[3:7] = q / np.linalg.norm(q)
    index.set_joints(qpos, rng.uniform(-joint_range, joint_range, 8))
    qvel = rng.normal(size=model.nv) * speed
    return qpos, qvel


def random_data(model, index, rng, *, forward: bool = True, **kw) -> mujoco.MjData:
    """An MjData at :func:`random_state` (torso at the origin), forwarded unless ``forward=False``."""
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = random_state(model, index, rng, position=False, **kw)
    if forward:
        mujoco.mj_forward(model, d)
    return d


EPS = float(np.finfo(float).eps)
"""Unit round-off of float64 (2.2e-16): the unit of every round-off bound in the tests."""


def roundoff(n_ops: float, scale):
    """Worst-case round-off bound n_ops·eps·scale.

    ``n_ops`` is the number of roundings along the longest chain that forms the
    compared value (an operation count, not a fitted constant) and ``scale`` the
    magnitude of the largest term in it (not of the result: cancelling terms
    leave their round-off behind).  ``scale`` may be an array (one bound per
    element).  Units are those of ``scale``.
    """
    return float(n_ops) * EPS * np.asarray(scale, dtype=float)
