"""Load the Aerobat MJCF and map names to indices in the paper's joint order.

The MJCF lists each body's hinges in kinematic order (mediolateral before
plunge, elbow before feathering), so ``qpos`` is *not* in the paper's order.
:class:`AerobatIndex` converts: every (…, 8) joint vector in this package is in
paper order [θp, θm, θe, θf] left, then right (``gait.JOINT_ORDER``); the
model's actuators are declared in that order, so ``ctrl`` is too.

Units: qpos in m and rad (quaternion w, x, y, z for the free joint), qvel in
m/s (world frame) and rad/s (body frame, ω_B^B).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from .gait import JOINT_ORDER

__all__ = [
    "MODEL_DIR",
    "BODY_NAMES",
    "model_path",
    "load_model",
    "AerobatIndex",
]

BODY_NAMES = ("torso", "arm_left", "wing_left", "arm_right", "wing_right")


def _find_model_dir() -> Path:
    here = Path(__file__).resolve().parent
    for cand in (here / "models", here.parent / "models"):
        if (cand / "aerobat.xml").is_file():
            return cand
    return here.parent / "models"


MODEL_DIR = _find_model_dir()
"""Folder holding ``aerobat.xml`` and ``scene.xml``."""


def model_path(scene: bool = False) -> Path:
    """Path of the bundled ``aerobat.xml`` (or ``scene.xml`` with ``scene=True``)."""
    return MODEL_DIR / ("scene.xml" if scene else "aerobat.xml")


def load_model(path: str | Path | None = None, *, scene: bool = False) -> mujoco.MjModel:
    """Compile an MJCF file into an ``MjModel``.

    Args:
        path: an MJCF file; defaults to the bundled model (or scene).
        scene: with ``path=None``, load ``scene.xml`` (floor, light, cameras).

    Raises:
        FileNotFoundError: the file does not exist (the message names it).
        ValueError: MuJoCo could not compile it (the message carries MuJoCo's
            reason), or it is not an Aerobat model (missing joints or bodies).
    """
    p = Path(path) if path is not None else model_path(scene)
    if not p.is_file():
        raise FileNotFoundError(
            f"Aerobat model file not found: {p}. Pass the path of an MJCF file, "
            f"or omit it to use the bundled {model_path()}."
        )
    try:
        model = mujoco.MjModel.from_xml_path(str(p))
    except ValueError as err:  # MuJoCo raises ValueError with the parser's message
        hint = ""
        if mujoco.get_mjcb_control() is not None:
            hint = (" (a MuJoCo control callback is installed: MuJoCo runs it while compiling, "
                    "so load models before starting a simulation)")
        raise ValueError(f"could not compile MJCF {p}: {err}{hint}") from None
    AerobatIndex(model)  # validates names
    return model


@dataclass(frozen=True, init=False)
class AerobatIndex:
    """Name → index maps of an Aerobat model, in the paper's joint order.

    Attributes:
        qpos_adr: (8,) qpos addresses of the hinges in paper order.
        dof_adr: (8,) dof addresses of the hinges in paper order.
        actuator_id: (8,) actuator ids in paper order (or −1 where absent).
        body: dict body name → id for the five bodies.
        free_qpos: qpos slice of the free joint (pos 0:3, quat 3:7).
        free_dof: dof slice of the free joint (linear 0:3 world, angular 3:6 body).
    """

    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    actuator_id: np.ndarray
    body: dict
    free_qpos: slice
    free_dof: slice

    def __init__(self, model: mujoco.MjModel) -> None:
        missing = [n for n in BODY_NAMES if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) < 0]
        missing += [n for n in JOINT_ORDER if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) < 0]
        if missing:
            raise ValueError(
                f"not an Aerobat model: missing bodies/joints {missing}; expected bodies "
                f"{BODY_NAMES} and hinges {JOINT_ORDER}"
            )
        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_ORDER]
        torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
        free = [j for j in range(model.njnt) if model.jnt_bodyid[j] == torso
                and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        if len(free) != 1:
            raise ValueError("not an Aerobat model: the torso must carry exactly one free joint")
        fq, fd = int(model.jnt_qposadr[free[0]]), int(model.jnt_dofadr[free[0]])
        object.__setattr__(self, "qpos_adr", np.array([model.jnt_qposadr[j] for j in jids], dtype=int))
        object.__setattr__(self, "dof_adr", np.array([model.jnt_dofadr[j] for j in jids], dtype=int))
        object.__setattr__(self, "actuator_id", np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in JOINT_ORDER], dtype=int))
        object.__setattr__(self, "body", {n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
                                          for n in BODY_NAMES})
        object.__setattr__(self, "free_qpos", slice(fq, fq + 7))
        object.__setattr__(self, "free_dof", slice(fd, fd + 6))

    # -- conversions ---------------------------------------------------------
    def joints(self, qpos: np.ndarray) -> np.ndarray:
        """Hinge angles in paper order from qpos (…, nq) → (…, 8), rad."""
        return np.asarray(qpos)[..., self.qpos_adr]

    def joint_rates(self, qvel: np.ndarray) -> np.ndarray:
        """Hinge rates in paper order from qvel (…, nv) → (…, 8), rad/s."""
        return np.asarray(qvel)[..., self.dof_adr]

    def set_joints(self, qpos: np.ndarray, theta: np.ndarray) -> None:
        """Write paper-order angles (8,) into qpos in place."""
        qpos[..., self.qpos_adr] = theta

    def set_joint_rates(self, qvel: np.ndarray, theta_dot: np.ndarray) -> None:
        """Write paper-order rates (8,) into qvel in place."""
        qvel[..., self.dof_adr] = theta_dot
