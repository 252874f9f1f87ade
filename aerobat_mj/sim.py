"""``simulate()``: one run of the constrained, aerodynamically loaded Aerobat.

Units: s, m, rad, N, N·m (see :mod:`aerobat_mj.params`).

On the native backend (the default wherever the plugins are built) a run of an
expressible gait is a batch of one of :func:`aerobat_mj.engine.run_native`: the
flight model stepped by ``mujoco.rollout``, with no Python in the loop, its gait
plugin applying the exact constraint or (``constraint="pd"`` with implicitfast
or implicit) the servo law.

``backend="python"`` (and every case the plugins cannot serve) runs the
readable references: one MuJoCo control callback installed for the run's
duration (always removed afterwards) that, at every integrator stage, (1)
writes the strip-integrated wing wrenches into ``xfrc_applied`` (unless the
model's aero plugin computes them) and (2) in ``constraint="exact"`` mode
solves the paper's Lagrange multiplier and applies it as joint torque.  In
``constraint="pd"`` mode the model's own position servos track the gait, with
velocity and acceleration feed-forward in the command (held over each step,
evaluated at mid-step).  ``aero_update="step"`` holds the aero force over each
step instead of re-evaluating it per stage (the batched simulator's scheme).

The shared machinery (settings, model variants, initial states, the divergence
guard, the Trajectory and metadata assembly) lives in :mod:`aerobat_mj.engine`
and is re-exported here under its historical names.
"""

from __future__ import annotations

import contextlib
import sys
import time as _time
from collections.abc import Callable

import mujoco
import numpy as np

from . import aero as _aero
from . import native
from .constraint import DEFAULT_BANDWIDTH_HZ, ExactConstraint, gait_state, pd_command
from .engine import (
    DEFAULT_INTEGRATOR,
    DEFAULT_PD_INTEGRATOR,
    DEFAULT_PD_TIMESTEP,
    DEFAULT_TIMESTEP,
    FLAP_RATE_PAPER,
    GUARD_INTERVAL,
    MAX_VALIDATED_TIMESTEP,
    NATIVE_PD_INTEGRATORS,
    SPEED_SAFETY,
    WING_REACH,
    DivergenceGuard,
    SimConfig,
    SimulationDiverged,
    aero_base_model,
    check_finite,
    describe_gait,
    divergence_hint,
    initial_state,
    max_validated_timestep,
    meta_record,
    native_exact_model,
    prepare_model,
    run_native,
    run_python,
)
from .gait import FlappingGait
from .model import AerobatIndex, aero_instance
from .params import PAPER
from .trajectory import Trajectory

__all__ = [
    "DEFAULT_TIMESTEP",
    "DEFAULT_INTEGRATOR",
    "DEFAULT_PD_INTEGRATOR",
    "DEFAULT_PD_TIMESTEP",
    "SimulationDiverged",
    "MAX_VALIDATED_TIMESTEP",
    "max_validated_timestep",
    "FLAP_RATE_PAPER",
    "WING_REACH",
    "SPEED_SAFETY",
    "DivergenceGuard",
    "GUARD_INTERVAL",
    "SimConfig",
    "AERO_BACKENDS",
    "BACKENDS",
    "resolve_aero_backend",
    "native_exact_model",
    "simulate",
    "initial_state",
    "prepare_model",
    "describe_gait",
]

AERO_BACKENDS = ("plugin", "python")
"""Where the aerodynamics run: ``"plugin"``, the native MuJoCo engine plugin ``aerobat.strip_aero``
inside the model (the default wherever it is built), or ``"python"``, the readable reference
(:class:`aerobat_mj.aero.AeroForce` through MuJoCo's process-global control callback)."""


def resolve_aero_backend(requested: str | None, cfg: SimConfig, model: mujoco.MjModel | None) -> str:
    """The aerodynamics backend a run uses: ``"plugin"``, ``"python"`` or ``"none"`` (no air).

    ``requested=None`` picks the plugin when it is built and the run can use it (the bundled
    model, or a model that carries the plugin; ``aero_update="stage"``), else the Python path,
    after a one-line notice if the plugin is not built.

    Raises:
        ValueError: an unknown backend, or a combination that would count the air twice or not
            at all (a model that carries the plugin with ``aero=None`` or ``aero_backend="python"``).
        aerobat_mj.native.NativeUnavailableError: ``"plugin"`` asked for but not built.
    """
    if requested not in (None, *AERO_BACKENDS):
        raise ValueError(f"aero_backend must be one of {AERO_BACKENDS} or None, got {requested!r}")
    carries = model is not None and aero_instance(model) >= 0
    if cfg.aero is None:
        if carries:
            raise ValueError("the model carries the aerobat.strip_aero plugin but aero=None: pass the plain "
                             "model (models/aerobat.xml) for a run without air")
        return "none"
    if carries:
        if requested == "python":
            raise ValueError("the model carries the aerobat.strip_aero plugin, so aero_backend='python' would "
                             "apply the air twice: pass the plain model, or aero_backend='plugin'")
        if cfg.aero_update != "stage":
            raise ValueError("aero_update='step' exists only in the Python path; pass the plain model")
        return "plugin"
    if requested == "python":
        return "python"
    if cfg.aero_update != "stage" or model is not None:
        if requested == "plugin":
            raise ValueError("aero_backend='plugin' needs aero_update='stage' and the bundled model "
                             "(model=None) or a model carrying the plugin (models/aerobat_aero.xml)")
        return "python"
    if native.available():
        return "plugin"
    if requested == "plugin":
        native.require()
    native.notice_once()
    return "python"


BACKENDS = ("native", "python")
"""How a run is computed: ``"native"`` (the default wherever the plugins are built): the physics
inside MuJoCo (aerodynamics plugin; for the exact constraint with a gait the plugin can express,
the constraint plugin too, stepped by ``mujoco.rollout`` with no Python in the loop), or
``"python"``: the readable references through MuJoCo's control callback."""

_NOTED: set[str] = set()


def _note_once(key: str, message: str) -> None:
    if key not in _NOTED:
        _NOTED.add(key)
        print(f"aerobat_mj: {message}", file=sys.stderr)



def _native_possible(backend: str | None, aero_backend: str | None, cfg: SimConfig, gait, model) -> bool:
    """Whether this run goes to the native engine (else the Python references), noting why not once."""
    if backend not in (None, *BACKENDS):
        raise ValueError(f"backend must be one of {BACKENDS} or None, got {backend!r}")
    if aero_backend not in (None, *AERO_BACKENDS):
        raise ValueError(f"aero_backend must be one of {AERO_BACKENDS} or None, got {aero_backend!r}")
    if backend == "python":
        return False
    pd = cfg.constraint == "pd"
    if pd and cfg.integrator not in NATIVE_PD_INTEGRATORS:
        if backend == "native":
            raise ValueError(f"backend='native' runs PD mode with {NATIVE_PD_INTEGRATORS}, not "
                             f"{cfg.integrator!r}: pass backend='python'")
        return False
    # PD mode's integrators have one stage per step, where the held air and the stage air coincide
    if aero_backend == "python" or model is not None or (cfg.aero_update != "stage" and not pd):
        if backend == "native":
            raise ValueError("backend='native' runs the bundled model with its aero plugin: drop model=, "
                             "aero_backend='python' and aero_update='step', or pass backend='python'")
        return False
    if not native.available():
        if backend == "native":
            native.require()
        return False
    if gait_state(gait) is None:
        if backend == "native":
            raise ValueError(f"backend='native': the constraint plugin cannot express a "
                             f"{type(gait).__name__} (only FlappingGait, PerchingGait and ClosedLoopTarget)")
        _note_once(f"gait:{type(gait).__name__}", f"a {type(gait).__name__} gait is not expressible by the "
                   "native constraint plugin; this run uses the Python constraint")
        return False
    return True



def simulate(gait=None, duration: float = 2.0, *, constraint: str = "exact", aero: str | None = "quasi-steady",
             wind=tuple(PAPER.wind), timestep: float | None = None, integrator: str | None = None,
             initial=None, n_strips: int | None = None, aero_update: str = "stage",
             bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ, model: mujoco.MjModel | None = None,
             progress: Callable[[float], None] | None = None,
             allow_unvalidated_timestep: bool = False, aero_backend: str | None = None,
             backend: str | None = None) -> Trajectory:
    """Simulate Aerobat following ``gait`` and return its :class:`Trajectory`.

    Args:
        gait: a gait (``gait(t) -> (θ, θ̇, θ̈)``, paper order, rad), a
            :class:`~aerobat_mj.constraint.ClosedLoopTarget`, or None for the
            paper's gait (eq. optimized_parameters).
        duration: simulated time, s.
        constraint: ``"exact"`` (Lagrange multiplier, eq. lagrangian_multiplier)
            or ``"pd"`` (the model's position servos).
        aero: ``"quasi-steady"`` (default), ``"paper"`` or None (no air).
        wind: air velocity, world frame, m/s (paper: [−2, 0, 0]).
        timestep: s (default :data:`DEFAULT_TIMESTEP` for exact, :data:`DEFAULT_PD_TIMESTEP` for pd).
        integrator: ``"RK4"`` (default for exact), ``"implicitfast"`` (default for
            pd), ``"euler"`` or ``"implicit"``.
        initial: ``"momentum"`` (default), ``"rest"``, or {"qpos", "qvel"}; see
            :func:`initial_state`.
        n_strips: aero strips per wing (default :data:`aerobat_mj.aero.DEFAULT_N_STRIPS`).
        aero_update: ``"stage"`` (every integrator stage) or ``"step"`` (held
            over each step).
        bandwidth_hz: PD servo bandwidth (PD mode only), Hz.
        model: an Aerobat ``MjModel`` (default: the bundled one; it is copied,
            never modified).
        progress: called with the simulated time after each step.  It may run
            other MuJoCo models: the run's callback acts on its own model and
            data only.
        allow_unvalidated_timestep: run a step beyond
            :data:`MAX_VALIDATED_TIMESTEP` for the chosen constraint and
            integrator with a ``UserWarning`` instead of refusing it.
        aero_backend: ``"plugin"`` (the native engine plugin inside the model),
            ``"python"`` (the reference callback) or None: the plugin wherever
            it is built and usable (see :func:`resolve_aero_backend`).  Both
            compute the same strip integral; tests/test_plugin.py holds them to
            round-off.  The recorded wing wrenches are the same in both.
        backend: ``"native"``, ``"python"`` or None (native wherever built): see
            :data:`BACKENDS`.  An exact run of an expressible gait then has no
            Python in its loop (``traj.meta["constraint_backend"] == "plugin"``);
            an arbitrary callable gait falls back to the Python constraint with a
            one-line note.

    Returns:
        A :class:`Trajectory` sampled at t = 0 and after every step.

    Raises:
        ValueError: a bad argument (the message names it), including a
            timestep beyond the validated one.
        SimulationDiverged: NaN/inf, a MuJoCo warning, or a speed or CoM
            displacement beyond :class:`DivergenceGuard`'s physical bounds, with the time.
        aerobat_mj.aero.CallbackBusyError: another simulation holds MuJoCo's callback.
    """
    gait = FlappingGait.paper() if gait is None else gait
    if not callable(gait):
        raise ValueError(f"gait must be callable as gait(t) -> (θ, θ̇, θ̈), got {type(gait).__name__}")
    cfg = SimConfig.make(duration, constraint, aero, wind, timestep, integrator, n_strips, aero_update,
                         bandwidth_hz, allow_unvalidated_timestep)
    _aero.ensure_callback_free()  # before load_model: MuJoCo runs the callback while compiling
    if _native_possible(backend, aero_backend, cfg, gait, model):
        return _simulate_native(gait, cfg, initial, progress)
    if backend == "python" and aero_backend is None and cfg.aero is not None:
        aero_backend = "python"
    requested_backend = backend
    backend = resolve_aero_backend(aero_backend, cfg, model)
    base = model
    if backend == "plugin" and model is None:
        base = aero_base_model(cfg.aero, cfg.n_strips)
    m, kp, kv, inertia = prepare_model(base, cfg)
    ix = AerobatIndex(m)
    d = mujoco.MjData(m)
    if backend == "plugin":
        adr = m.plugin_stateadr[aero_instance(m)]
        d.plugin_state[adr:adr + 3] = cfg.wind  # the plugin's wind is its per-simulation state
    qpos0, qvel0 = initial_state(m, gait, initial)
    d.qpos[:], d.qvel[:] = qpos0, qvel0
    n_steps = int(round(cfg.duration / cfg.timestep))
    dt = cfg.timestep

    aero_hook = (_aero.AeroForce(m, wind=np.array(cfg.wind), aero_model=cfg.aero, n_strips=cfg.n_strips)
                 if cfg.aero else None)
    exact = ExactConstraint(m, gait) if cfg.constraint == "exact" else None
    hooks = []
    if backend == "python" and cfg.aero_update == "stage":
        hooks.append(aero_hook)
    if exact is not None:
        hooks.append(exact)

    act = ix.actuator_id
    warn0 = np.zeros(int(mujoco.mjtWarning.mjNWARNING))
    wall0 = _time.perf_counter()
    hint = divergence_hint(cfg)
    guard: DivergenceGuard | None = None
    lin = slice(ix.free_dof.start, ix.free_dof.start + 3)  # the free joint's linear velocity
    guard_every = max(1, int(GUARD_INTERVAL / dt + 1e-9))

    def set_step_inputs(i: int) -> None:
        if cfg.constraint == "pd":
            th, thd, thdd = gait(d.time + 0.5 * dt)
            d.ctrl[act] = pd_command(th, thd, thdd, kp, kv, inertia)
        if aero_hook is not None and cfg.aero_update == "step":
            mujoco.mj_fwdPosition(m, d)
            mujoco.mj_fwdVelocity(m, d)
            aero_hook(m, d)

    def wrench():
        if backend == "plugin":
            return aero_hook.measure(m, d)
        return aero_hook.force, aero_hook.torque

    def check_guard(i: int, rec) -> None:
        nonlocal guard
        if guard is None:
            guard = DivergenceGuard(gait, rec.com[0], rec.comv[0], cfg.wind, float(np.linalg.norm(m.opt.gravity)),
                                    t0=float(rec.time[0]), hint=hint)
        if i % guard_every == 0 or i == n_steps:
            guard.check(float(d.time), d.qvel[lin], d.subtree_linvel, rec.com[i], rec.comv[i])

    check_finite(d, warn0)
    with _aero.control_callback(*hooks, model=m, data=d) if hooks else contextlib.nullcontext():
        rec, n_rec, _ = run_python(
            m, d, n_steps, cfg.integrator, inputs=set_step_inputs, target=lambda t: gait(t)[0],
            torque=(lambda: exact.lam) if exact is not None else (lambda: d.actuator_force[act]),
            wrench=wrench if aero_hook is not None else None, after_sample=check_guard,
            check=lambda i: check_finite(d, warn0, full=(i % 50 == 0)), progress=progress)

    check_finite(d, warn0)
    meta = meta_record(
        gait, cfg, initial, wall0, aero_backend=backend,
        backend="python" if requested_backend == "python" or backend == "python" else "native",
        constraint_backend="python" if cfg.constraint == "exact" else "servos",
        divergence_guard={"speed_limit_m_s": guard.speed_limit, "peak_ratios": dict(guard.peaks)})
    if cfg.constraint == "pd":
        meta["pd"] = {"bandwidth_hz": cfg.bandwidth_hz, "kp": kp.tolist(), "kv": kv.tolist()}
    return rec.trajectory(ix, n_rec, meta)


def _simulate_native(gait, cfg: SimConfig, initial, progress) -> Trajectory:
    """One run with the physics inside MuJoCo (the exact constraint or PD mode's servo law): a batch
    of one of :func:`aerobat_mj.engine.run_native`, the function ``simulate_batch`` runs natively."""
    n_steps = int(round(cfg.duration / cfg.timestep))
    report = None if progress is None else (lambda done, k: progress(done * cfg.timestep))
    run = run_native(cfg, [gait], [cfg.duration], [cfg.wind], [initial], nthread=0, keep=True, progress=report,
                    chunk_steps=n_steps if progress is None else max(1, n_steps // 50),
                    hint=divergence_hint(cfg))
    if run.failures:
        raise run.failures[0].error()
    return run.trajectory(0)


