"""Closed-loop runs: the model's hinges driven by a controller's servo law.

:func:`simulate_controlled` runs on the engine (:mod:`aerobat_mj.engine`): the model prepared
with ``implicitfast`` (the servo damping implicit), the air in the native plugin inside MuJoCo
(or, with ``backend="python"`` or a plain user model, the Python reference through MuJoCo's
control callback), the controller called in Python only at its control rate between engine
steps, and one :class:`~aerobat_mj.trajectory.Trajectory` assembly.  Units: s, rad, N·m.
"""

from __future__ import annotations

import time as _time

import mujoco
import numpy as np

from .. import native
from ..engine import (
    QVEL_LIMIT,
    ReferenceSetup,
    SimConfig,
    SimulationDiverged,
    check_finite,
    meta_record,
    plan_run,
    run_loop,
)
from ..params import PAPER
from ..trajectory import Trajectory

__all__ = ["simulate_controlled", "QVEL_LIMIT"]


def _gain_vector(value, name: str) -> np.ndarray:
    """A servo gain as an (8,) array: a scalar broadcasts; it must be finite and non-negative."""
    try:
        g = np.broadcast_to(np.asarray(value, dtype=float), (8,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"controller.{name} must be a number or 8 numbers (paper joint order), "
                         f"got {value!r}") from None
    if not np.all(np.isfinite(g)) or np.any(g < 0):
        raise ValueError(f"controller.{name} must be finite and non-negative, got {g.tolist()}")
    return g


def _control_every(control_rate_hz, dt: float) -> int:
    """The controller's period in engine steps: 1 for None (every step), else round(1/(rate·dt)) when
    the rate (Hz) divides the step rate (a one-line ValueError otherwise)."""
    if control_rate_hz is None:
        return 1
    if not (isinstance(control_rate_hz, (int, float)) and np.isfinite(control_rate_hz) and control_rate_hz > 0):
        raise ValueError(f"control_rate_hz must be a positive number of Hz, got {control_rate_hz!r}")
    every = int(round(1.0 / (control_rate_hz * dt)))
    if every < 1 or abs(every * dt * control_rate_hz - 1.0) > 1e-6:
        raise ValueError(f"control_rate_hz = {control_rate_hz:g} Hz is not the step rate {1 / dt:g} Hz divided "
                         f"by a whole number: use e.g. {1 / (dt * max(1, every)):g} Hz")
    return every


def simulate_controlled(controller, duration: float, *, aero: str | None = "quasi-steady",
                        wind=tuple(PAPER.wind), timestep: float | None = None, initial=None,
                        n_strips: int | None = None, model: mujoco.MjModel | None = None,
                        stop_on_divergence: bool = True, t_start: float = 0.0,
                        control_rate_hz: float | None = None, backend: str | None = None) -> Trajectory:
    """Simulate Aerobat with its hinges driven by ``controller``'s servo law.

    The controller acts through the model's own position servos (gains
    ``controller.kp``, ``controller.kd``; command ``controller.command(t, θ)``
    held until the controller's next call), integrated with ``implicitfast`` so that the servo
    damping is implicit: with weak servos a hinge's inertia can drop to
    ~4e-9 kg·m², and an explicit kd/I ≈ 3e5 s⁻¹ diverges at any practical step.
    The air acts at every stage: in the native plugin ``aerobat.strip_aero`` (``backend="native"``,
    the default wherever it is built, with the bundled model or a model carrying the plugin) or in
    the Python reference through MuJoCo's control callback (``backend="python"``, or a plain
    ``model``); ``traj.meta["aero_backend"]`` says which.  A model carrying the plugin run with
    ``aero=None`` keeps its own configured air.  With ``stop_on_divergence=False`` a
    diverging run is cut at the divergence and returned (``meta["diverged_at"]``
    holds the time), since "unstable after the manoeuvre" is itself a result.

    ``controller.kp`` and ``controller.kd`` may be scalars (one gain for all
    hinges, as the paper's PID) or (8,) per-joint arrays in paper order (e.g.
    :func:`aerobat_mj.constraint.pd_gains`).  A controller that also defines
    ``observe(t, qpos, qvel)`` is given the full MuJoCo state (time s, qpos
    (15,), qvel (14,); read-only copies) before each ``command`` — that is how a
    state-feedback controller measures the torso attitude and rate; a
    controller with a ``target(t)`` method has its own joint targets recorded
    as ``traj.target`` (otherwise ``reference(t)``).  ``t_start``
    (s) is the simulated time of the initial state (default 0), so a run can
    resume from a recorded state; the initial state is ``initial`` as in
    :func:`aerobat_mj.sim.initial_state` (evaluated at ``t_start``).

    ``control_rate_hz`` (Hz; default None: every step) is the rate at which the controller runs:
    every round(1/(rate·timestep)) steps it observes, commands (evaluated at the middle of the
    step it is called in) and advances by its period; the engine steps in between with the
    command held.  At the step rate the results are those of a per-step controller.
    """
    if not (isinstance(t_start, (int, float)) and np.isfinite(t_start)):
        raise ValueError(f"t_start must be a finite number of seconds, got {t_start!r}")
    kp = _gain_vector(controller.kp, "kp")
    kd = _gain_vector(controller.kd, "kd")
    cfg = SimConfig.make(duration, "pd", aero, wind, timestep, "implicitfast", n_strips, "stage", 1.0)
    dt = cfg.timestep
    every = _control_every(control_rate_hz, dt)
    if model is not None and not isinstance(model, mujoco.MjModel):
        raise ValueError(f"model must be a mujoco.MjModel, got {type(model).__name__}")
    if backend not in (None, "native", "python"):
        raise ValueError(f"backend must be 'native', 'python' or None, got {backend!r}")
    if backend == "native":
        native.require()
    python = backend == "python"
    plan = plan_run(cfg, [controller.reference], backend="python" if python else None,
                    aero_backend="python" if python else None, models=[model], controlled=True)
    air = plan.air
    if backend == "native" and air == "python":
        raise ValueError("backend='native' needs the bundled model (model=None) or a model carrying the "
                         "aero plugin (models/aerobat_aero.xml)")
    wall0 = _time.perf_counter()
    ref = controller.reference
    run = ReferenceSetup(cfg, plan, ref, model=model, initial=initial, wind=None, t_start=t_start, gains=(kp, kd))
    m, ix, d = run.m, run.ix, run.d
    observe = getattr(controller, "observe", None)
    target_of = getattr(controller, "target", None)
    if not callable(target_of):
        target_of = ref
    n = int(round(cfg.duration / dt))
    act = ix.actuator_id
    warn0 = np.zeros(int(mujoco.mjtWarning.mjNWARNING))
    controller.reset()

    def tick(i: int) -> None:  # the controller's call: between engine steps, in Python, at its rate
        if i % every == 0:
            if observe is not None:
                observe(d.time, d.qpos.copy(), d.qvel.copy())
            d.ctrl[act] = controller.command(d.time + 0.5 * dt, ix.joints(d.qpos))

    def advance(i: int) -> None:
        if i % every == 0:
            controller.advance(d.time, ix.joints(d.qpos), dt * every)

    def check(i: int) -> None:
        check_finite(d, warn0, full=(i % 50 == 0))
        if np.abs(d.qvel).max() > QVEL_LIMIT:
            raise SimulationDiverged(f"simulation diverged at t = {d.time:.6f} s (|qvel| > {QVEL_LIMIT:g})",
                                     float(d.time))

    with run.callback(run.air if air == "python" else None):
        rec, n_rec, failure = run_loop(
            m, d, n, "implicitfast", inputs=tick, target=lambda t: np.array(target_of(t)[0]),
            torque=lambda: d.actuator_force[act], wrench=run.wrench if run.air is not None else None,
            before_step=advance, check=check, stop_on_failure=stop_on_divergence)
    meta = meta_record(cfg, plan, wall0, gait=ref, initial=initial, controller=type(controller).__name__,
                       constraint="none (servo torques)",
                       diverged_at=None if failure is None else failure.time,
                       control_rate_hz=1.0 / (dt * every),
                       gains={"kp": _jsonable(controller.kp), "kd": _jsonable(controller.kd),
                              "ki": _jsonable(getattr(controller, "ki", 0.0))})
    if failure is not None:
        meta["failed"] = {"time": failure.time, "message": failure.message}
    return rec.trajectory(ix, n_rec, meta)


def _jsonable(v):
    a = np.asarray(v, dtype=float)
    return float(a) if a.ndim == 0 else a.tolist()
