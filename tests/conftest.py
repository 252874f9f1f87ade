"""Shared fixtures: the model, its index, and a deterministic RNG."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from aerobat_mj.model import AerobatIndex, load_model  # noqa: E402


@pytest.fixture(autouse=True)
def _no_leftover_callback():
    """Every test starts and ends with no MuJoCo control callback installed."""
    mujoco.set_mjcb_control(None)
    yield
    leftover = mujoco.get_mjcb_control()
    mujoco.set_mjcb_control(None)
    assert leftover is None, "a test left a MuJoCo control callback installed"


@pytest.fixture(scope="session")
def model() -> mujoco.MjModel:
    return load_model()


@pytest.fixture(scope="session")
def index(model) -> AerobatIndex:
    return AerobatIndex(model)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20201)
