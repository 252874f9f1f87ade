"""What a run records, and the one assembly of its results.

* :class:`Records`: the one recorder, per-sample arrays of one run (filled sample by sample by the
  reference loop, or from the native engine's states and sensors by :meth:`Records.from_states`);
* :meth:`Records.trajectory`: the one :class:`~aerobat_mj.trajectory.Trajectory` assembly;
* :func:`meta_record`: the one metadata record (``Trajectory.meta``, ``BatchResult.meta``);
* :class:`BatchResult`, :class:`BatchDiverged`: the outcome of a batch.

Units: s, m, m/s, rad, rad/s, N, N·m, kg·m²/s.
"""

from __future__ import annotations

import time as _time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..gait import JOINT_ORDER, describe_gait
from ..model import AerobatIndex
from ..trajectory import Trajectory, euler_zyx_continuous, quat_to_mat
from .config import SimConfig

__all__ = ["Records", "meta_record", "BatchResult", "BatchDiverged", "sensor_slices"]


def sensor_slices(m: mujoco.MjModel) -> dict[str, slice]:
    """Each named sensor's slice of ``sensordata``."""
    return {m.sensor(i).name: slice(int(m.sensor_adr[i]), int(m.sensor_adr[i] + m.sensor_dim[i]))
            for i in range(m.nsensor)}


class Records:
    """Per-sample arrays of one run (N samples): time (s), qpos, qvel, joint targets (rad), joint
    torques (N·m), Π about the CoM (kg·m²/s), CoM position (m) and velocity (m/s), each wing's
    aerodynamic force (N) and moment about its elbow (N·m), world frame, (N, 2, 3)."""

    def __init__(self, N: int, nq: int, nv: int) -> None:
        self.time = np.zeros(N)
        self.qpos = np.zeros((N, nq))
        self.qvel = np.zeros((N, nv))
        self.target = np.zeros((N, 8))
        self.torque = np.zeros((N, 8))
        self.angmom = np.zeros((N, 3))
        self.com = np.zeros((N, 3))
        self.comv = np.zeros((N, 3))
        self.af = np.zeros((N, 2, 3))
        self.at = np.zeros((N, 2, 3))

    @classmethod
    def from_states(cls, m: mujoco.MjModel, state: np.ndarray, sens: np.ndarray, gait,
                    ix: AerobatIndex) -> Records:
        """The records of the native engine: ``state`` (N, nstate) full physics states of the flight
        model ``m`` and ``sens`` (N, nsensordata) the sensors at each of them (Π, CoM, the hinge
        torques and, with air, the wing wrenches); the targets are ``gait`` at the sample times."""
        rec = cls.__new__(cls)
        n, nq, nv = state.shape[0], m.nq, m.nv
        sl = sensor_slices(m)
        rec.time = state[:, 0].copy()
        rec.qpos = state[:, 1:1 + nq].copy()
        rec.qvel = state[:, 1 + nq:1 + nq + nv].copy()
        rec.target = np.asarray(gait(rec.time)[0])
        if "wing_wrench" in sl:
            w = sens[:, sl["wing_wrench"]].reshape(n, 2, 6)
            rec.af, rec.at = w[:, :, 0:3].copy(), w[:, :, 3:6].copy()
        else:
            rec.af = np.zeros((n, 2, 3))
            rec.at = np.zeros((n, 2, 3))
        if f"lambda_{JOINT_ORDER[0]}" in sl:
            rec.torque = np.column_stack([sens[:, sl[f"lambda_{j}"]][:, 0] for j in JOINT_ORDER])
        else:  # the servo law: its sensors hold kp·(u − θ); the damping −kv·θ̇ is the hinges' joint damping
            kv = m.dof_damping[ix.dof_adr]
            rec.torque = np.column_stack([sens[:, sl[f"servo_{j}"]][:, 0] for j in JOINT_ORDER]) \
                - kv * ix.joint_rates(rec.qvel)
        rec.angmom = sens[:, sl["angular_momentum"]].copy()
        rec.com = sens[:, sl["com_pos"]].copy()
        rec.comv = sens[:, sl["com_vel"]].copy()
        return rec

    def record(self, i: int, d: mujoco.MjData, torso: int) -> None:
        """Sample i of the reference loop from ``d`` (after ``mj_forward`` and ``mj_subtreeVel``):
        time, qpos, qvel and the torso tree's Π, CoM and CoM velocity."""
        self.time[i] = d.time
        self.qpos[i] = d.qpos
        self.qvel[i] = d.qvel
        self.angmom[i] = d.subtree_angmom[torso]
        self.com[i] = d.subtree_com[torso]
        self.comv[i] = d.subtree_linvel[torso]

    def trajectory(self, ix: AerobatIndex, n: int, meta: dict) -> Trajectory:
        """The first n samples as a :class:`Trajectory`; the joint angles, rates, body rates and
        continuous ZYX Euler angles are derived here."""
        qpos, qvel = self.qpos[:n], self.qvel[:n]
        return Trajectory(
            time=self.time[:n], qpos=qpos, qvel=qvel, joints=ix.joints(qpos), joint_rates=ix.joint_rates(qvel),
            target=self.target[:n], omega_body=qvel[:, ix.free_dof][:, 3:6].copy(),
            euler=euler_zyx_continuous(quat_to_mat(qpos[:, 3:7])), angular_momentum=self.angmom[:n],
            com_pos=self.com[:n], com_vel=self.comv[:n], torque=self.torque[:n], aero_force=self.af[:n],
            aero_torque=self.at[:n], meta=meta)


def _initial_kind(initial) -> str | None:
    return initial if isinstance(initial, str) or initial is None else "given"


def meta_record(cfg: SimConfig, plan, wall0: float, *, gait=None, initial=None, duration: float | None = None,
                wind=None, **extra) -> dict:
    """The one metadata record of a run or a batch: the settings of ``cfg`` (``duration`` s and
    ``wind`` m/s override them for a batch member), the run plan (``plan.as_meta()``: which engine,
    where the air was computed, which variant, why), the gait (if given), the initial state's kind,
    the wall time since ``wall0`` (s, ``time.perf_counter``) and MuJoCo's version; ``extra`` is added."""
    meta = {}
    if gait is not None:
        meta["gait"] = describe_gait(gait)
    meta.update({
        "duration": cfg.duration if duration is None else float(duration),
        "constraint": cfg.constraint,
        "aero": cfg.aero,
        "wind": list(cfg.wind) if wind is None else np.asarray(wind, dtype=float).tolist(),
        "timestep": cfg.timestep,
        "integrator": cfg.integrator,
        "n_strips": cfg.n_strips,
        "aero_update": cfg.aero_update,
        "timestep_validated": cfg.timestep_validated,
    })
    if cfg.constraint == "pd":
        meta["bandwidth_hz"] = cfg.bandwidth_hz
    if plan is not None:
        meta.update(plan.as_meta())
    if gait is not None:
        meta["initial"] = _initial_kind(initial)
    meta["wall_time_s"] = _time.perf_counter() - wall0
    meta["mujoco"] = mujoco.__version__
    meta.update(extra)
    return meta


class BatchDiverged(RuntimeError):
    """Some members of a batch diverged (raised by :meth:`BatchResult.raise_if_failed`).

    Attributes:
        failed: member → simulated time of the failure, s.
        messages: member → reason.
    """

    def __init__(self, failed: dict[int, float], messages: dict[int, str]) -> None:
        self.failed = dict(failed)
        self.messages = dict(messages)
        shown = "; ".join(f"member {k} at t = {t:.6f} s: {messages.get(k, '')}"
                          for k, t in list(self.failed.items())[:5])
        more = f" (and {len(self.failed) - 5} more)" if len(self.failed) > 5 else ""
        super().__init__(f"{len(self.failed)} batch member(s) diverged: {shown}{more}")


@dataclass(eq=False)
class BatchResult(Sequence):
    """The outcome of :func:`aerobat_mj.simulate_batch`.

    It is a sequence of its primary output: the trajectories
    (``returns="trajectories"``) or the gait costs (``returns="costs"``), so
    ``list(result)`` and ``result[k]`` work as on a list and, in costs mode,
    ``np.asarray(result)`` is the cost vector.

    Attributes:
        returns: "trajectories" or "costs".
        trajectories: one :class:`Trajectory` per member (trajectories mode,
            else None); a failed member's stops at its last valid sample.
        costs: (nsim,) gait cost Σ_{i≥1} z_iᵀQz_i (``Trajectory.gait_cost``);
            ``failed_cost`` (default NaN) for failed members.
        user_costs: (nsim,) the sums of ``cost_fn`` over the samples, or None;
            ``failed_cost`` for failed members.
        failed: member → simulated time of its failure, s (the engine's one
            :class:`aerobat_mj.engine.Failure` record: the first non-finite state, a
            MuJoCo stop, or a divergence-guard violation).
        messages: member → reason of its failure.
        n_steps: steps of the longest member (its samples: n_steps + 1).
        wall_time_s: wall time of the whole batch, s.
        meta: the settings of the run and its plan (:func:`meta_record`).
    """

    returns: str
    trajectories: list[Trajectory] | None
    costs: np.ndarray
    user_costs: np.ndarray | None
    failed: dict[int, float] = field(default_factory=dict)
    messages: dict[int, str] = field(default_factory=dict)
    n_steps: int = 0
    wall_time_s: float = 0.0
    meta: dict = field(default_factory=dict)

    @property
    def _values(self):
        return self.trajectories if self.returns == "trajectories" else self.costs

    def __len__(self) -> int:
        return len(self.costs)

    def __getitem__(self, k):
        return self._values[k]

    def __iter__(self) -> Iterator:
        return iter(self._values)

    def __array__(self, dtype=None, copy=None):
        if self.returns != "costs":
            raise TypeError("a trajectories BatchResult is not an array; use result.costs")
        return np.asarray(self.costs, dtype=dtype)

    @property
    def ok(self) -> np.ndarray:
        """(nsim,) bool: members that ran to the end."""
        mask = np.ones(len(self.costs), dtype=bool)
        mask[list(self.failed)] = False
        return mask

    def raise_if_failed(self) -> None:
        """Raise :class:`BatchDiverged` if any member failed."""
        if self.failed:
            raise BatchDiverged(self.failed, self.messages)
