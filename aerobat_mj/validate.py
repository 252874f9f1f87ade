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

The reference model is plain Python: about :data:`REFERENCE_S_PER_SIM_S` s of wall
time per simulated second, which is almost all of a call's time.  A call that would
make it simulate more than :data:`MAX_REFERENCE_SIM_S` is refused unless
``allow_long=True`` (``aerobat validate --allow-long``); ``progress`` reports each
phase with its expected and its measured wall time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from . import reference as ref
from ._namesake import make_callable
from .aero import AeroForce
from .gait import FlappingGait
from .model import AerobatIndex, load_model
from .params import PAPER
from .sim import simulate
from .trajectory import quat_to_mat

__all__ = ["TOLERANCES", "COST_REL_TOLERANCE", "REFERENCE_S_PER_SIM_S", "MAX_REFERENCE_SIM_S", "MAX_STATES", "cost_tolerance",
           "reference_sim_seconds", "check_length", "ValidationReport", "validate", "paper_order_permutation", "to_reference_state"]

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


REFERENCE_S_PER_SIM_S = 7.0
"""Wall time of the reference model per simulated second at the 0.2-ms step, s: about 7 s on an idle
2-core machine (twice that under load; ``scripts/performance_table.py`` measures it).  Used for the
estimate given before a run is refused; a running :func:`validate` measures its own rate."""

MAX_REFERENCE_SIM_S = 20.0
"""The most simulated seconds (s) a :func:`validate` call may ask of the reference model without
``allow_long=True``: five times the paper's check (``cost_duration=2``: 2 s for the trajectories and the
cost, 2 s more for the sensitivity run), about 2.5 min at :data:`REFERENCE_S_PER_SIM_S`.  Beyond it a
call takes many minutes, and the short-horizon limits (:data:`TOLERANCES`) are stated for ≤ 0.3 s, so
a longer ``duration`` is most likely a slip (100 for 1.00)."""


MAX_STATES = 10_000
"""The most random states (``n_states``) a :func:`validate` call may compare without ``allow_long=True``:
about 4 ms each (M, h and the aero force in both models), so 40 s; the default is 100."""


def reference_sim_seconds(duration: float, cost_duration: float | None = None) -> float:
    """Simulated seconds the reference model runs in a :func:`validate` call: the common horizon
    max(duration, cost_duration), plus the perturbed cost run when ``cost_duration`` is given."""
    return max(duration, cost_duration or 0.0) + (cost_duration or 0.0)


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
    """Largest differences between the two simulators (see :data:`TOLERANCES`).

    ``phase_wall_s`` holds each phase's wall time, s (static checks, the runs of each simulator)."""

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
    phase_wall_s: dict = field(default_factory=dict)

    def limits(self, scale: float = 1.0) -> dict[str, float]:
        """Each judged difference's limit × ``scale``: :data:`TOLERANCES`, and ``cost_rel`` when compared."""
        out = {k: tol * scale for k, tol in TOLERANCES.items()}
        if self.cost_rel is not None:
            out["cost_rel"] = self.cost_tolerance * scale
        return out

    def failures_at(self, scale: float = 1.0) -> list[str]:
        """The differences beyond their limit × ``scale`` (a NaN fails)."""
        return [k for k, lim in self.limits(scale).items() if not (abs(getattr(self, k)) <= lim)]

    @property
    def failures(self) -> list[str]:
        return self.failures_at(1.0)

    @property
    def ok(self) -> bool:
        return not self.failures

    def to_json(self) -> dict:
        d = asdict(self)
        d["failures"] = self.failures
        d["tolerances"] = TOLERANCES
        return d

    def format(self, scale: float = 1.0) -> str:
        """The report as printed: one line per difference with its limit × ``scale`` and verdict."""
        st = self.settings
        aero = st.get("aero") or "none"
        wind = ", ".join(f"{w:g}" for w in st.get("wind", ()))
        lines = [f"MuJoCo vs reference: {st.get('duration')} s, aero {aero}, wind [{wind}] m/s, "
                 f"step {st.get('timestep', 0) * 1e3:g} ms, {st.get('n_strips')} strips, "
                 f"{st.get('n_states')} random states"]
        scaled = f" × {scale:g}" if scale != 1.0 else ""
        limits = self.limits(scale)
        for k in TOLERANCES:
            v, lim = getattr(self, k), limits[k]
            lines.append(f"  {k:14s} {v:10.3e}   (limit {lim:.2g}{scaled and f' = {TOLERANCES[k]:.0e}' + scaled})"
                         f"  {'ok' if v <= lim else 'FAIL'}")
        lines.append(f"  {'so3_error':14s} {self.so3_error:10.3e}   (reference ‖RᵀR − I‖)")
        if self.cost_mujoco is not None:
            lim = limits["cost_rel"]
            lines.append(f"  gait cost over {st.get('cost_duration')} s: MuJoCo {self.cost_mujoco:.6g}, "
                         f"reference {self.cost_reference:.6g}")
            lines.append(f"  {'cost_rel':14s} {self.cost_rel:10.3e}   (limit {lim:.2g}"
                         f"{scaled and f' = {self.cost_tolerance:.0e}' + scaled})  "
                         f"{'ok' if abs(self.cost_rel) <= lim else 'FAIL'}")
        if self.sensitivity:
            push = next((v["perturbation_rad_s"] for v in self.sensitivity.values() if isinstance(v, dict)), None)
            lines.append(f"  sensitivity: each simulator again with the initial torso rate pushed by {push:g} rad/s "
                         f"(how far two correct simulators can drift apart):")
            for name in ("mujoco", "reference"):
                v = self.sensitivity.get(name)
                if v:
                    lines.append(f"    {('MuJoCo' if name == 'mujoco' else 'reference') + ':':11s}"
                                 f" position {v['position_separation_at_end_m']:.2e} m apart at the end "
                                 f"(×{v['growth_factor']:.2g} since the first step), "
                                 f"cost changed {v['cost_change_rel']:+.1e} (relative)")
            sep = self.sensitivity.get("mujoco_vs_reference_position_at_end_m")
            if sep is not None:
                lines.append(f"    MuJoCo vs reference, unperturbed: {sep:.2e} m apart at the end")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.format()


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


def _positive(name: str, value, *, allow_none: bool = False) -> float | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
    return float(value)


def check_length(duration: float, cost_duration: float | None, allow_long: bool = False, *, n_states: int = 0,
                 names: tuple[str, str, str, str] = ("duration", "cost_duration", "n_states", "allow_long=True")) -> None:
    """Refuse (ValueError) a call that asks more than :data:`MAX_REFERENCE_SIM_S` of the reference
    model, or more than :data:`MAX_STATES` random states, naming the argument, the expected wall time
    and the fix; ``names`` are the words for ``duration``, ``cost_duration``, ``n_states`` and the
    override (the CLI passes its options)."""
    if allow_long:
        return
    sim_s = reference_sim_seconds(duration, cost_duration)
    if sim_s > MAX_REFERENCE_SIM_S:
        longer = 0 if duration >= (cost_duration or 0.0) else 1
        value = (duration, cost_duration)[longer]
        minutes = sim_s * REFERENCE_S_PER_SIM_S / 60
        raise ValueError(f"{names[longer]} {value:g} s makes the reference model simulate {sim_s:g} s, about "
                         f"{minutes:.0f} min of wall time at {REFERENCE_S_PER_SIM_S:g} s per simulated second, beyond "
                         f"the {MAX_REFERENCE_SIM_S:g} s a check may take (validate.MAX_REFERENCE_SIM_S); use a "
                         f"shorter one (the paper's check: {names[0]} 0.3, {names[1]} 2), or {names[3]} to run it "
                         f"anyway")
    if n_states > MAX_STATES:
        raise ValueError(f"{names[2]} {n_states} is beyond the {MAX_STATES} random states a check may take "
                         f"(validate.MAX_STATES; about {MAX_STATES * 4e-3:.0f} s); use fewer, or {names[3]} to "
                         f"run it anyway")


class _Phases:
    """Runs and times the phases of a :func:`validate` call, reporting each through ``progress``."""

    def __init__(self, progress: Callable[[str], None] | None) -> None:
        self.progress, self.wall = progress, {}
        self.ref_rate: float | None = None

    def say(self, line: str) -> None:
        if self.progress is not None:
            self.progress(line)

    def run(self, name: str, what: str, fn, expect_s: float | None = None):
        self.say(f"{what}" + (f", about {_duration(expect_s)}" if expect_s is not None else "") + " ...")
        t = time.perf_counter()
        out = fn()
        self.wall[name] = time.perf_counter() - t
        self.say(f"  done in {_duration(self.wall[name])}")
        return out


def _duration(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def _cost_and_sensitivity(report, ph, gait, mj, rf, init, model, n: int, rate: float, *, aero, wind, timestep,
                          n_strips, cost_duration: float, perturbation: float) -> None:
    """The gait cost of both simulators over ``cost_duration`` (s), and each one's growth of a
    ``perturbation`` (rad/s) of the initial torso rate, into ``report``."""
    w = wind
    report.cost_mujoco = mj.gait_cost()
    report.cost_reference = rf.gait_cost()
    report.cost_rel = report.cost_reference / report.cost_mujoco - 1.0
    report.cost_tolerance = cost_tolerance(timestep)
    push = np.r_[0, 0, 0, perturbation, perturbation, perturbation, np.zeros(model.nv - 6)]
    mj2 = ph.run("mujoco_perturbed", f"MuJoCo again, initial torso rate pushed by {perturbation:g} rad/s: "
                                     f"{cost_duration:g} s",
                 lambda: simulate(gait, cost_duration, aero=aero, wind=tuple(w), timestep=timestep,
                                  n_strips=n_strips, initial={"qpos": mj.qpos[0], "qvel": mj.qvel[0] + push}))
    rf2 = ph.run("reference_perturbed", f"reference model again, pushed: {cost_duration:g} s",
                 lambda: ref.simulate_reference(gait, cost_duration, timestep=timestep, aero=aero, wind=tuple(w),
                                                n_strips=n_strips, initial=_perturbed(init, perturbation)),
                 expect_s=rate * cost_duration)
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


def validate(gait=None, *, duration: float = 0.3, aero: str | None = "quasi-steady", wind=tuple(PAPER.wind),
             timestep: float = 2e-4, n_strips: int = 16, n_states: int = 100, seed: int = 0,
             cost_duration: float | None = None, perturbation: float = 1e-9,
             progress: Callable[[str], None] | None = None, allow_long: bool = False) -> ValidationReport:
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
        progress: called with one line of text: first the estimate of the whole call's wall time
            (from the reference model's speed, measured on a few steps), then each phase's start
            and end (with its expected and measured wall time); e.g. ``print``.
        allow_long: run even if the reference model would simulate more than
            :data:`MAX_REFERENCE_SIM_S`, or ``n_states`` exceeds :data:`MAX_STATES`.

    Raises:
        ValueError: a bad argument (the message names it), or a call beyond
            :data:`MAX_REFERENCE_SIM_S` without ``allow_long``.
    """
    t_wall = time.perf_counter()
    duration = _positive("duration", duration)
    cost_duration = _positive("cost_duration", cost_duration, allow_none=True)
    if isinstance(n_states, bool) or not isinstance(n_states, (int, np.integer)) or n_states < 1:
        raise ValueError(f"n_states must be a positive integer, got {n_states!r}")
    check_length(duration, cost_duration, allow_long, n_states=int(n_states))
    gait = FlappingGait.paper() if gait is None else gait
    model = load_model()
    index = AerobatIndex(model)
    w = np.asarray(wind, float)
    settings = {"duration": duration, "aero": aero, "wind": w.tolist(), "timestep": timestep,
                "n_strips": n_strips, "n_states": n_states, "cost_duration": cost_duration}
    report = ValidationReport(settings=settings)
    ph = _Phases(progress)
    horizon = max(duration, cost_duration or 0.0)

    # the reference model's speed here, from a few steps (it dominates the call's wall time)
    t = time.perf_counter()
    n_cal = 10
    ref.simulate_reference(gait, n_cal * timestep, timestep=timestep, aero=aero, wind=tuple(w), n_strips=n_strips)
    rate = (time.perf_counter() - t) / (n_cal * timestep)
    sim_s = reference_sim_seconds(duration, cost_duration)
    ph.say(f"validate: about {_duration(rate * sim_s)} in all: the reference model simulates {sim_s:g} s at "
           f"{rate:.1f} s per simulated second here")

    ph.run("static", f"static checks: M, h and the aero force at {n_states} random states",
           lambda: _static_checks(report, model, index, aero, w, n_states, seed, n_strips))
    ph.say(f"  M {report.M_rel:.2e}, h {report.h_rel:.2e}, aero {report.aero_rel:.2e} (relative)")

    # one common initial state: MuJoCo's momentum-consistent start
    mj = ph.run("mujoco", f"MuJoCo: {horizon:g} s",
                lambda: simulate(gait, horizon, aero=aero, wind=tuple(w), timestep=timestep, n_strips=n_strips))
    q0, qd0 = to_reference_state(index, mj.qpos[0], mj.qvel[0])
    init = {"R": q0[:9].reshape(3, 3), "p": q0[9:12], "theta": q0[12:20], "omega_body": qd0[0:3],
            "pdot": qd0[3:6], "theta_dot": qd0[6:14]}
    rf = ph.run("reference", f"reference model: {horizon:g} s",
                lambda: ref.simulate_reference(gait, horizon, timestep=timestep, aero=aero, wind=tuple(w),
                                               n_strips=n_strips, initial=init),
                expect_s=rate * horizon)
    n = min(len(mj.time), len(rf.time))
    k = int(np.searchsorted(mj.time[:n], duration + 1e-12))
    sl = slice(0, k)
    report.attitude_rad = float(_rot_angle(mj.rotation[sl], rf.R[sl]).max())
    report.position_m = float(np.abs(mj.body_pos[sl] - rf.p[sl]).max())
    report.joints_rad = float(np.abs(mj.joints[sl] - rf.theta[sl]).max())
    report.momentum_rel = float(np.abs(mj.angular_momentum[sl] - rf.angular_momentum[sl]).max()
                                / max(np.abs(rf.angular_momentum[sl]).max(), 1e-300))
    report.so3_error = float(np.max(rf.so3_error[:n]))
    ph.say(f"  trajectories over {duration:g} s: attitude {report.attitude_rad:.2e} rad, "
           f"position {report.position_m:.2e} m")
    if cost_duration:
        _cost_and_sensitivity(report, ph, gait, mj, rf, init, model, n, rate, aero=aero, wind=w, timestep=timestep,
                              n_strips=n_strips, cost_duration=cost_duration, perturbation=perturbation)
    report.phase_wall_s = dict(ph.wall)
    report.wall_time_s = time.perf_counter() - t_wall
    return report


make_callable(__name__, validate)  # aerobat_mj.validate(...) works whether it is the module or the function
