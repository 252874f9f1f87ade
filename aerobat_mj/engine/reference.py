"""The reference engine: the readable Python loop.

It steps one ``MjData`` in Python, records every sample, and computes in Python what the native
engine computes inside MuJoCo: the exact constraint's λ (:class:`aerobat_mj.constraint.ExactConstraint`)
and the air (:class:`aerobat_mj.aero.AeroForce`), both through MuJoCo's control callback, installed
for the run only (unless a given model carries the aero plugin, or the plugin is asked for).  It
serves what the native engine cannot express (see :mod:`aerobat_mj.engine.plan`): arbitrary
callable gaits, controllers called between steps, PD mode with Euler or RK4, air held over each
step of RK4, models other than the bundled robot, and machines without the compiled plugins.  The
native engine matches it to round-off (tests/test_engine.py, tests/test_gait_plugin.py).

PD mode drives the model's own position servos with the package's gains, the command
``pd_command(gait(t + h/2))`` (velocity and acceleration feed-forward) held over each step.
Units: s, m, rad, N, N·m.
"""

from __future__ import annotations

import contextlib
import time as _time
from collections.abc import Callable

import mujoco
import numpy as np

from .. import aero as _aero
from ..constraint import ExactConstraint, pd_command
from ..model import AerobatIndex, aero_instance
from .config import SimConfig, divergence_hint
from .guard import DivergenceGuard, Failure, SimulationDiverged, check_finite, guard_every
from .records import Records, meta_record
from .variants import aero_base_model, initial_state, reference_variant

__all__ = ["ADVANCE", "run_loop", "ReferenceSetup", "run_reference"]

ADVANCE: dict[str, Callable[[mujoco.MjModel, mujoco.MjData], None]] = {
    "RK4": lambda m, d: mujoco.mj_RungeKutta(m, d, 4),
    "euler": mujoco.mj_Euler,
    "implicitfast": mujoco.mj_implicit,
    "implicit": mujoco.mj_implicit,
}
"""One integrator step after ``mj_forward``, by integrator name (``mj_implicit`` serves both
implicit integrators: it reads the model's choice)."""


def run_loop(m: mujoco.MjModel, d: mujoco.MjData, n_steps: int, integrator: str, *,
             inputs: Callable[[int], None], target: Callable[[float], np.ndarray],
             torque: Callable[[], np.ndarray], wrench: Callable[[], tuple] | None = None,
             after_sample: Callable[[int, Records], None] | None = None,
             before_step: Callable[[int], None] | None = None, check: Callable[[int], None],
             progress: Callable[[float], None] | None = None,
             stop_on_failure: bool = True) -> tuple[Records, int, Failure | None]:
    """Step ``m``/``d`` in Python, n_steps steps of ``integrator``, recording n_steps + 1 samples.

    Per sample i: ``inputs(i)`` (servo commands, held forces), ``mj_forward`` and ``mj_subtreeVel``,
    the record (``target(t)``, ``torque()``, ``wrench()`` -> (force, moment) or zeros), then
    ``after_sample(i, records)`` (e.g. the divergence guard); then, unless it is the last sample,
    ``before_step(i)`` (a controller's state update), the integrator step, ``check(i)`` (raises
    :class:`SimulationDiverged`) and ``progress(t)``.  Any MuJoCo callback (the Python references)
    is the caller's to install around this call.

    Returns (records, samples recorded, failure): with ``stop_on_failure`` a failure raises; else
    the run is cut there and the failure returned.
    """
    rec = Records(n_steps + 1, m.nq, m.nv)
    torso = AerobatIndex(m).body["torso"]
    advance = ADVANCE[integrator]
    n_rec = n_steps + 1
    failure = None
    for i in range(n_steps + 1):
        inputs(i)
        mujoco.mj_forward(m, d)
        mujoco.mj_subtreeVel(m, d)
        rec.record(i, d, torso)
        rec.target[i] = target(d.time)
        rec.torque[i] = torque()
        if wrench is not None:
            rec.af[i], rec.at[i] = wrench()
        try:
            if after_sample is not None:
                after_sample(i, rec)
            if i == n_steps:
                break
            if before_step is not None:
                before_step(i)
            advance(m, d)
            check(i)
        except SimulationDiverged as err:
            if stop_on_failure:
                raise
            failure = Failure(err.time, str(err))
            n_rec = i + 1
            break
        if progress is not None:
            progress(d.time)
    return rec, n_rec, failure


class ReferenceSetup:
    """The reference loop's model, data and air for one run (the one set-up of
    :func:`run_reference` and :func:`aerobat_mj.control.simulate_controlled`).

    The model variant (:func:`~aerobat_mj.engine.variants.reference_variant` of the given model,
    or of the bundled one with the aero plugin where ``plan.air`` is "plugin"), an ``MjData`` at
    the initial state (evaluated at ``t_start``, s), the plugin's wind (m/s) in its state, and the
    Python air (:class:`aerobat_mj.aero.AeroForce`), which either applies the air (``plan.air ==
    "python"``) or measures what the plugin applies (for the records).

    Attributes:
        m, ix, d: the model, its index, its data.  kp, kv, inertia: the servo gains (None for the
        exact constraint).  air: the AeroForce, or None without air.  wind: (3,) m/s.
    """

    def __init__(self, cfg: SimConfig, plan, gait, *, model: mujoco.MjModel | None, initial, wind,
                 t_start: float = 0.0, gains: tuple | None = None) -> None:
        self.plan = plan
        self.wind = np.array(cfg.wind if wind is None else wind, dtype=float)
        base = aero_base_model(cfg.aero, cfg.n_strips) if (plan.air == "plugin" and model is None) else model
        self.m, self.kp, self.kv, self.inertia = reference_variant(base, cfg, gains=gains)
        self.ix = AerobatIndex(self.m)
        self.d = mujoco.MjData(self.m)
        if plan.air == "plugin":
            adr = self.m.plugin_stateadr[aero_instance(self.m)]
            self.d.plugin_state[adr:adr + 3] = self.wind  # the plugin's wind is its per-simulation state
        self.d.qpos[:], self.d.qvel[:] = initial_state(self.m, gait, initial, t0=float(t_start))
        self.d.time = float(t_start)
        self.air = (_aero.AeroForce(self.m, wind=self.wind, aero_model=cfg.aero, n_strips=cfg.n_strips)
                    if cfg.aero is not None and plan.air in ("python", "plugin") else None)

    def wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """The wings' wrenches of the current sample (world frame, N and N·m about the elbows): those
        the Python air applied, or those the plugin applies, measured at the same state."""
        if self.plan.air == "plugin":
            return self.air.measure(self.m, self.d)
        return self.air.force, self.air.torque

    def callback(self, *hooks):
        """MuJoCo's control callback with ``hooks`` (None entries skipped) for this run's model and
        data only, or a no-op context when there are none."""
        hooks = [h for h in hooks if h is not None]
        return _aero.control_callback(*hooks, model=self.m, data=self.d) if hooks else contextlib.nullcontext()


def run_reference(cfg: SimConfig, plan, gait, *, initial=None, model: mujoco.MjModel | None = None,
                  wind=None, duration: float | None = None, progress: Callable[[float], None] | None = None,
                  stop_on_failure: bool = True, **extra):
    """One run of ``gait`` on the reference loop as ``plan`` says; returns (Trajectory, Failure or None).

    Args:
        cfg: the validated settings; plan: its :class:`~aerobat_mj.engine.plan.RunPlan`.
        initial: the initial state's choice (:func:`~aerobat_mj.engine.variants.initial_state`).
        model: the given model (None: the bundled robot, with the aero plugin where ``plan.air``
            is "plugin"); copied, never modified.
        wind: this member's air velocity, m/s (default ``cfg.wind``); duration: s (default ``cfg``'s).
        progress: called with the simulated time after each step.
        stop_on_failure: raise :class:`SimulationDiverged` (else the trajectory is cut at the failure).
        extra: added to the metadata.
    """
    dur = cfg.duration if duration is None else float(duration)
    run = ReferenceSetup(cfg, plan, gait, model=model, initial=initial, wind=wind)
    m, ix, d, kp, kv, inertia = run.m, run.ix, run.d, run.kp, run.kv, run.inertia
    n_steps = int(round(dur / cfg.timestep))
    dt = cfg.timestep
    held = plan.air == "python" and cfg.aero_update == "step"
    exact = ExactConstraint(m, gait) if cfg.constraint == "exact" else None
    act = ix.actuator_id
    warn0 = np.zeros(int(mujoco.mjtWarning.mjNWARNING))
    wall0 = _time.perf_counter()
    guard: DivergenceGuard | None = None
    lin = slice(ix.free_dof.start, ix.free_dof.start + 3)  # the free joint's linear velocity
    every = guard_every(dt)
    hint = divergence_hint(cfg)

    def set_step_inputs(i: int) -> None:
        if kp is not None:
            th, thd, thdd = gait(d.time + 0.5 * dt)
            d.ctrl[act] = pd_command(th, thd, thdd, kp, kv, inertia)
        if held:
            mujoco.mj_fwdPosition(m, d)
            mujoco.mj_fwdVelocity(m, d)
            run.air(m, d)

    def check_guard(i: int, rec: Records) -> None:
        nonlocal guard
        if guard is None:
            guard = DivergenceGuard(gait, rec.com[0], rec.comv[0], run.wind, float(np.linalg.norm(m.opt.gravity)),
                                    t0=float(rec.time[0]), hint=hint)
        if i % every == 0 or i == n_steps:
            guard.check(float(d.time), d.qvel[lin], d.subtree_linvel, rec.com[i], rec.comv[i])

    check_finite(d, warn0)
    python_air = run.air if plan.air == "python" and not held else None
    with run.callback(python_air, exact):
        rec, n_rec, failure = run_loop(
            m, d, n_steps, cfg.integrator, inputs=set_step_inputs, target=lambda t: gait(t)[0],
            torque=(lambda: exact.lam) if exact is not None else (lambda: d.actuator_force[act]),
            wrench=run.wrench if run.air is not None else None, after_sample=check_guard,
            check=lambda i: check_finite(d, warn0, full=(i % 50 == 0)), progress=progress,
            stop_on_failure=stop_on_failure)
    if failure is None:
        try:
            check_finite(d, warn0)
        except SimulationDiverged as err:
            if stop_on_failure:
                raise
            failure = Failure(err.time, str(err))
    meta = meta_record(cfg, plan, wall0, gait=gait, initial=initial, duration=dur, wind=run.wind,
                       divergence_guard={"speed_limit_m_s": guard.speed_limit, "peak_ratios": dict(guard.peaks)})
    if kp is not None:
        meta["pd"] = {"bandwidth_hz": cfg.bandwidth_hz, "kp": kp.tolist(), "kv": kv.tolist()}
    if failure is not None:
        meta["failed"] = {"time": failure.time, "message": failure.message}
    meta.update(extra)
    return rec.trajectory(ix, n_rec, meta), failure
