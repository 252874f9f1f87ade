"""The record of one simulation: :class:`Trajectory`, saved as ``.npz``.

All arrays share the leading time axis N.  Units: s, m, m/s, rad, rad/s,
kg·m²/s, N, N·m.  Joint vectors are in the paper's order (``gait.JOINT_ORDER``).
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ._atomic import atomic_output, check_output_path, json_default
from .params import COST_WEIGHTS
from .so3 import euler_zyx, euler_zyx_continuous, quat_to_mat

# euler_zyx, euler_zyx_continuous and quat_to_mat live in aerobat_mj.so3; re-exported here (their former home)

__all__ = ["Trajectory", "euler_zyx", "euler_zyx_continuous", "quat_to_mat"]


@dataclass
class Trajectory:
    """One simulated run, sampled at every step (plus t = 0).

    Attributes:
        time: (N,) s.
        qpos: (N, 15) MuJoCo positions (free joint: m and quaternion w, x, y, z).
        qvel: (N, 14) MuJoCo velocities (free joint: world m/s, body rad/s).
        joints, joint_rates: (N, 8) hinge angles (rad) and rates (rad/s), paper order.
        target: (N, 8) the constraint's θ_c (or servo reference), rad.
        omega_body: (N, 3) ω_B^B, the torso's angular velocity in its own frame, rad/s.
        euler: (N, 3) torso roll, pitch, yaw (ZYX), rad, continuous in time
            (:func:`euler_zyx_continuous`), for plots.
        angular_momentum: (N, 3) Π about the system CoM, world frame, kg·m²/s (eq. angular_momentum).
        com_pos, com_vel: (N, 3) system centre of mass, m and m/s, world frame.
        torque: (N, 8) joint torques (λ in exact mode, servo torque in PD mode), N·m.
        aero_force, aero_torque: (N, 2, 3) left/right wing wrench, world frame, N and
            N·m about each elbow (zero without aero).
        meta: settings of the run (JSON-serialisable).
    """

    time: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    joints: np.ndarray
    joint_rates: np.ndarray
    target: np.ndarray
    omega_body: np.ndarray
    euler: np.ndarray
    angular_momentum: np.ndarray
    com_pos: np.ndarray
    com_vel: np.ndarray
    torque: np.ndarray
    aero_force: np.ndarray
    aero_torque: np.ndarray
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.time.shape[0])

    @property
    def body_pos(self) -> np.ndarray:
        """(N, 3) torso CoM position p_B, m."""
        return self.qpos[:, 0:3]

    @property
    def body_vel(self) -> np.ndarray:
        """(N, 3) torso CoM velocity ṗ_B, world frame, m/s."""
        return self.qvel[:, 0:3]

    @property
    def rotation(self) -> np.ndarray:
        """(N, 3, 3) torso rotation R_B."""
        return quat_to_mat(self.qpos[:, 3:7])

    def gait_cost(self, Q=COST_WEIGHTS, reference_step: float | None = None) -> float:
        """Σ_i z_iᵀ·Q·z_i with z = [Π; ṗ_B,z] (eq. optimizer), over all samples after t = 0.

        The paper's cost is a sum over simulation steps, so its scale depends on
        the step.  ``reference_step`` (s) rescales it by dt/reference_step, e.g.
        2e-4 to compare a 0.1 ms PD run with a 0.2 ms exact run.
        """
        q = np.asarray(Q, dtype=float)
        z = np.concatenate([self.angular_momentum, self.body_vel[:, 2:3]], axis=1)[1:]
        c = float(np.sum(z * z * q))
        if reference_step is not None:
            dt = float(self.meta.get("timestep") or np.median(np.diff(self.time)))
            c *= dt / reference_step
        return c

    def save(self, path: str | Path) -> Path:
        """Write a compressed ``.npz`` atomically (temporary name, then rename).

        Raises:
            ValueError: ``path`` does not end in ``.npz`` (it is not renamed silently).
            FileNotFoundError: its directory does not exist.
        """
        p = check_output_path(path, (".npz",))
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "meta"}
        with atomic_output(p) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, meta=np.array(json.dumps(self.meta, default=json_default)), **arrays)
        return p

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """Read a trajectory written by :meth:`save`, checking every array.

        Raises:
            FileNotFoundError: no such file.
            ValueError: not a readable ``.npz`` (truncated, a renamed ``.npy``,
                pickled objects), or a field is missing or has the wrong dtype or
                shape (the message names the file and the field).
        """
        p = Path(path)
        if p.is_dir():
            raise ValueError(f"{p}: is a directory, expected a trajectory .npz file")
        if not p.is_file():
            raise FileNotFoundError(f"trajectory file not found: {p}")
        what = "not an aerobat trajectory file (a .npz written by Trajectory.save / aerobat simulate --out)"
        try:
            z = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error):
            raise ValueError(f"{p}: {what}") from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError(f"{p}: {what}; it holds a single {type(z).__name__}, not an .npz archive")
        with z:
            missing = [n for n in (*_FIELD_SHAPES, "meta") if n not in z.files]
            if missing:
                raise ValueError(f"{p}: {what}: it lacks the field{'s' if len(missing) > 1 else ''} "
                                 f"{', '.join(missing)}")
            try:
                arrays = {n: z[n] for n in (*_FIELD_SHAPES, "meta")}
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as err:
                raise ValueError(f"{p}: {what}: damaged or unreadable field ({type(err).__name__}: {err})") from None
        kw = _check_arrays(p, arrays)
        return cls(meta=_check_meta(p, arrays["meta"]), **kw)


_FIELD_SHAPES: dict[str, tuple[int, ...]] = {
    "time": (),
    "qpos": (15,),
    "qvel": (14,),
    "joints": (8,),
    "joint_rates": (8,),
    "target": (8,),
    "omega_body": (3,),
    "euler": (3,),
    "angular_momentum": (3,),
    "com_pos": (3,),
    "com_vel": (3,),
    "torque": (8,),
    "aero_force": (2, 3),
    "aero_torque": (2, 3),
}
"""Trailing shape of every array of a :class:`Trajectory` (all lead with N samples)."""


def _check_arrays(p: Path, arrays: dict) -> dict[str, np.ndarray]:
    """The arrays as float64, after checking dtype, shape and a common N; ValueError naming the field."""
    out: dict[str, np.ndarray] = {}
    n = None
    for name, tail in _FIELD_SHAPES.items():
        a = arrays[name]
        if a.dtype.kind != "f":
            raise ValueError(f"{p}: field '{name}' has dtype {a.dtype}, expected floating point numbers")
        if a.ndim != 1 + len(tail) or tuple(a.shape[1:]) != tail:
            raise ValueError(f"{p}: field '{name}' has shape {a.shape}, expected (N, {', '.join(map(str, tail))})"
                             if tail else f"{p}: field '{name}' has shape {a.shape}, expected (N,)")
        if n is None:
            n = a.shape[0]
            if n < 1:
                raise ValueError(f"{p}: field 'time' is empty, expected at least one sample")
        elif a.shape[0] != n:
            raise ValueError(f"{p}: field '{name}' has {a.shape[0]} samples but 'time' has {n}")
        out[name] = np.asarray(a, dtype=float)
    t = out["time"]
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ValueError(f"{p}: field 'time' must be finite and strictly increasing")
    return out


def _check_meta(p: Path, meta: np.ndarray) -> dict:
    if meta.shape != () or meta.dtype.kind not in "US":
        raise ValueError(f"{p}: field 'meta' must be a JSON string, got an array of dtype {meta.dtype} "
                         f"and shape {meta.shape}")
    try:
        d = json.loads(str(meta))
    except json.JSONDecodeError as err:
        raise ValueError(f"{p}: field 'meta' is not JSON ({err.msg})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{p}: field 'meta' must be a JSON object, got a {type(d).__name__}")
    return d
