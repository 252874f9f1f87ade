"""Cross-validation: the MuJoCo path against the independent SO(3) reference model.

:func:`validate` runs both simulators on the same gait, aero reading and wind
and returns (and prints) the largest differences of

* the mass matrix M, the bias h and the generalized aero force at random states;
* the trajectories over a short horizon: attitude (rotation angle), position,
  joint angles and Π;
* optionally the 2-s gait cost, with each simulator's own sensitivity: the
  open-loop flapping is chaotic, so the growth of a 1e-9 perturbation in each
  simulator alone bounds how far two correct simulators can agree.

Units: rad, m, kg·m²/s; "relative" differences are max|a − b| / max|b|.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from . import reference as ref
from .aero import AeroForce
from .gait import FlappingGait
from .model import AerobatIndex, load_model
from .params import PAPER
from .sim import simulate
from .trajectory import quat_to_mat

__all__ = ["TOLERANCES", "COST_REL_TOLERANCE", "cost_tolerance", "ValidationReport", "validate", "paper_order_permutation", "to_reference_state"]

TOLERANCES = {
    "M_rel": 1e-10,
    "h_rel": 1e-10,
    "aero_rel": 1e-10,
    "attitude_rad": 1e-6,
    "position_m": 1e-6,
    "joints_rad": 1e-8,
    "momentum_rel": 1e-5,
}
"""Pass/fail limits for :func:`validate` (the short-horizon trajectory ones apply over ≤ 0.3 s)."""

COST_REL_TOLERANCE = 1e-3
"""Limit on |cost_reference / cost_mujoco − 1| at the 2e-4 s step (the gait cost, ``cost_duration`` > 0).

Error model: both simulators are 4th-order RK schemes at the same step, so each cost carries its own
truncation error.  Halving the exact path's step from 2e-4 s to 1e-4 s changes the cost by 9e-5
relative (docs/BATCH.md §5), so each is within ≈ 16/15·9e-5 ≈ 1e-4 of the h → 0 limit and two correct
simulators differ by ≤ 2e-4; the limit leaves a factor 5.  Round-off amplification is far smaller (a
1e-9 perturbation moves the cost by ~1e-12, docs/VALIDATION.md).  A real modelling difference (the wind
off by 0.5 m/s, a mirrored sign) moves the 2-s cost by percent."""


def cost_tolerance(timestep: float) -> float:
    """:data:`COST_REL_TOLERANCE` scaled to ``timestep`` (s) by the RK4 order, (h / 2e-4 s)⁴, never below it."""
    return COST_REL_TOLERANCE * max(1.0, (float(timestep) / 2e-4) ** 4)


def paper_order_permutation(index: AerobatIndex) -> np.ndarray:
    """perm with qvel[perm] = q_d, q_d = [ω_B^B, ṗ_B, θ̇ (paper order)] (the reference's order)."""
    fd = index.free_dof.start
    return np.concatenate([np.arange(fd + 3, fd + 6), np.arange(fd, fd + 3), index.dof_adr])


def to_reference_state(index: AerobatIndex, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo (qpos, qvel) → the reference's (q (20,), q_d (14,))."""
    R = quat_to_mat(qpos[3:7])
    q = ref.pack_q(R, qpos[0:3], index.joints(qpos))
    return q, np.asarray(qvel)[paper_order_permutation(index)]


@dataclass
class ValidationReport:
    """Largest differences between the two simulators (see :data:`TOLERANCES`)."""

    settings: dict
    M_rel: float = np.nan
    h_rel: float = np.nan
    aero_rel: float = np.nan
    attitude_rad: float = np.nan
    position_m: float = np.nan
    joints_rad: float = np.nan
    momentum_rel: float = np.nan
    so3_error: float = np.nan
    cost_mujoco: float | None = None
    cost_reference: float | None = None
    cost_rel: float | None = None
    cost_tolerance: float | None = None
    sensitivity: dict = field(default_factory=dict)
    wall_time_s: float = 0.0

    @property
    def failures(self) -> list[str]:
        out = [k for k, tol in TOLERANCES.items() if not (getattr(self, k) <= tol)]
        if self.cost_rel is not None and not (abs(self.cost_rel) <= self.cost_tolerance):
            out.append("cost_rel")
        return out

    @property
    def ok(self) -> bool:
        return not self.failures

    def to_json(self) -> dict:
        d = asdict(self)
        d["failures"] = self.failures
        d["tolerances"] = TOLERANCES
        return d

    def __str__(self) -> str:
        lines = [f"MuJoCo vs reference ({self.settings})"]
        for k, tol in TOLERANCES.items():
            v = getattr(self, k)
            lines.append(f"  {k:14s} {v:10.3e}   (limit {tol:.0e})  {'ok' if v <= tol else 'FAIL'}")
        lines.append(f"  {'so3_error':14s} {self.so3_error:10.3e}   (reference ‖RᵀR − I‖)")
        if self.cost_mujoco is not None:
            ok = abs(self.cost_rel) <= self.cost_tolerance
            lines.append(f"  gait cost over {self.settings.get('cost_duration')} s: MuJoCo {self.cost_mujoco:.6g}, "
                         f"reference {self.cost_reference:.6g}")
            lines.append(f"  {'cost_rel':14s} {self.cost_rel:10.3e}   (limit {self.cost_tolerance:.0e})  "
                         f"{'ok' if ok else 'FAIL'}")
        for k, v in self.sensitivity.items():
            lines.append(f"  sensitivity {k}: {v}")
        return "\n".join(lines)


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    Rrel = np.einsum("nji,njk->nik", Ra, Rb)
    c = np.clip((np.trace(Rrel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    # accurate for small angles: use the skew part
    s = 0.5 * np.stack([Rrel[:, 2, 1] - Rrel[:, 1, 2], Rrel[:, 0, 2] - Rrel[:, 2, 0],
                        Rrel[:, 1, 0] - Rrel[:, 0, 1]], axis=1)
    return np.arctan2(np.linalg.norm(s, axis=1), c)


def _static_checks(report: ValidationReport, model, index, aero, wind, n_states, seed, n_strips) -> None:
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(model)
    perm = paper_order_permutation(index)
    hook = AeroForce(model, wind=wind, aero_model=aero or "quasi-steady", n_strips=n_strips)
    Mmj = np.zeros((model.nv, model.nv))
    eM = eh = ea = 0.0
    for _ in range(n_states):
        d.qpos[:] = model.qpos0
        d.qpos[0:3] = rng.normal(size=3)
        qq = rng.normal(size=4)
        d.qpos[3:7] = qq / np.linalg.norm(qq)
        index.set_joints(d.qpos, rng.uniform(-np.pi, np.pi, 8))
        d.qvel[:] = rng.normal(size=model.nv) * 3
        d.xfrc_applied[:] = 0.0
        mujoco.mj_forward(model, d)
        q, qd = to_reference_state(index, d.qpos, d.qvel)
        mujoco.mj_fullM(model, d, Mmj)
        Mp = Mmj[np.ix_(perm, perm)]
        Mr = ref.mass_matrix(q)
        eM = max(eM, np.abs(Mr - Mp).max() / np.abs(Mp).max())
        hp = d.qfrc_bias[perm]
        eh = max(eh, np.abs(ref.bias(q, qd) - hp).max() / np.abs(hp).max())
        hook(model, d)
        g = np.zeros(model.nv)
        for b in hook.body_ids:
            mujoco.mj_applyFT(model, d, d.xfrc_applied[b, :3].copy(), d.xfrc_applied[b, 3:].copy(),
                              d.xipos[b].copy(), int(b), g)
        ga = ref.aero_generalized_force(q, qd, wind=np.asarray(wind), model=aero or "quasi-steady",
                                        n_strips=n_strips)
        ea = max(ea, np.abs(ga - g[perm]).max() / max(np.abs(g).max(), 1e-300))
    report.M_rel, report.h_rel, report.aero_rel = float(eM), float(eh), float(ea)


def _perturbed(initial: dict, eps: float) -> dict:
    """The same start with the torso rate shifted by eps (the joints still follow the gait)."""
    out = {k: np.array(v, float) for k, v in initial.items()}
    out["omega_body"] = out["omega_body"] + eps
    return out


def validate(gait=None, *, duration: float = 0.3, aero: str | None = "quasi-steady", wind=tuple(PAPER.wind),
             timestep: float = 2e-4, n_strips: int = 16, n_states: int = 100, seed: int = 0,
             cost_duration: float | None = None, perturbation: float = 1e-9,
             verbose: bool = False) -> ValidationReport:
    """Run both simulators and report their largest differences.

    Args:
        gait: default the paper's gait.
        duration: horizon of the trajectory comparison, s.
        aero: 'quasi-steady', 'paper' or None.
        wind: m/s, world frame.
        timestep: both simulators' RK4 step, s.
        n_states: random states for the M, h and aero comparison.
        cost_duration: also compare the gait cost over this many seconds (the
            paper's 2 s takes ~1 min) and measure each simulator's growth of a
            ``perturbation`` (rad/s on the initial torso rate).
    """
    t_wall = time.perf_counter()
    gait = FlappingGait.paper() if gait is None else gait
    model = load_model()
    index = AerobatIndex(model)
    w = np.asarray(wind, float)
    settings = {"duration": duration, "aero": aero, "wind": w.tolist(), "timestep": timestep,
                "n_strips": n_strips, "n_states": n_states, "cost_duration": cost_duration}
    report = ValidationReport(settings=settings)
    _static_checks(report, model, index, aero, w, n_states, seed, n_strips)
    if verbose:
        print(f"static checks done: M {report.M_rel:.2e}, h {report.h_rel:.2e}, aero {report.aero_rel:.2e}")

    # one common initial state: MuJoCo's momentum-consistent start
    horizon = max(duration, cost_duration or 0.0)
    mj = simulate(gait, horizon, aero=aero, wind=tuple(w), timestep=timestep, n_strips=n_strips)
    q0, qd0 = to_reference_state(index, mj.qpos[0], mj.qvel[0])
    init = {"R": q0[:9].reshape(3, 3), "p": q0[9:12], "theta": q0[12:20], "omega_body": qd0[0:3],
            "pdot": qd0[3:6], "theta_dot": qd0[6:14]}
    rf = ref.simulate_reference(gait, horizon, timestep=timestep, aero=aero, wind=tuple(w), n_strips=n_strips,
                                initial=init)
    n = min(len(mj.time), len(rf.time))
    k = int(np.searchsorted(mj.time[:n], duration + 1e-12))
    sl = slice(0, k)
    report.attitude_rad = float(_rot_angle(mj.rotation[sl], rf.R[sl]).max())
    report.position_m = float(np.abs(mj.body_pos[sl] - rf.p[sl]).max())
    report.joints_rad = float(np.abs(mj.joints[sl] - rf.theta[sl]).max())
    report.momentum_rel = float(np.abs(mj.angular_momentum[sl] - rf.angular_momentum[sl]).max()
                                / max(np.abs(rf.angular_momentum[sl]).max(), 1e-300))
    report.so3_error = float(np.max(rf.so3_error[:n]))
    if verbose:
        print(f"trajectories over {duration} s: attitude {report.attitude_rad:.2e} rad, "
              f"position {report.position_m:.2e} m")
    if cost_duration:
        report.cost_mujoco = mj.gait_cost()
        report.cost_reference = rf.gait_cost()
        report.cost_rel = report.cost_reference / report.cost_mujoco - 1.0
        report.cost_tolerance = cost_tolerance(timestep)
        mj2 = simulate(gait, cost_duration, aero=aero, wind=tuple(w), timestep=timestep, n_strips=n_strips,
                       initial={"qpos": mj.qpos[0], "qvel": mj.qvel[0] + np.r_[0, 0, 0, perturbation,
                                                                               perturbation, perturbation,
                                                                               np.zeros(model.nv - 6)]})
        rf2 = ref.simulate_reference(gait, cost_duration, timestep=timestep, aero=aero, wind=tuple(w),
                                     n_strips=n_strips, initial=_perturbed(init, perturbation))
        runs = {"mujoco": (mj.body_pos, mj2.body_pos, mj.gait_cost(), mj2.gait_cost()),
                "reference": (rf.p, rf2.p, rf.gait_cost(), rf2.gait_cost())}
        for name, (pa, pb, ca, cb) in runs.items():
            m_ = min(len(pa), len(pb))
            sep = np.abs(pa[:m_] - pb[:m_]).max(axis=1)
            report.sensitivity[name] = {
                "perturbation_rad_s": perturbation,
                "position_separation_at_end_m": float(sep[-1]),
                # how much the separation grew from the first step to the end
                "growth_factor": float(sep[-1] / max(sep[1], 1e-300)),
                "cost_change_rel": float(cb / ca - 1.0),
            }
        sep_mr = np.abs(mj.body_pos[:n] - rf.p[:n]).max(axis=1)
        report.sensitivity["mujoco_vs_reference_position_at_end_m"] = float(sep_mr[-1])
    report.wall_time_s = time.perf_counter() - t_wall
    return report
