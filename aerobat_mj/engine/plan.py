"""The one run plan: which loop runs, where the air is computed, which model variant, and why.

Every entry point (``simulate``, ``simulate_batch``, the controlled runs) asks :func:`plan_run`
and follows its answer, a frozen :class:`RunPlan` that is kept in the run's metadata
(``traj.meta["plan"]``).  There are two engines:

``"native"``
    :func:`aerobat_mj.engine.native.run_native`: ``mujoco.rollout`` of the flight model, with the
    gait plugin's exact λ or its servo law and the aero plugin inside MuJoCo, no Python in the
    loop, 1..n members (per-member models included).
``"reference"``
    :func:`aerobat_mj.engine.reference.run_loop`: the readable Python loop (the Python λ and air
    through MuJoCo's control callback, or the plugins in a given model), for what the native
    engine cannot express: arbitrary callable gaits, controllers between steps, PD mode with Euler
    or RK4, air held over the steps of a multi-stage integrator, models that are not the bundled
    robot up to their inertias, and a machine without the compiled plugins.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import mujoco

from .. import native
from ..constraint import gait_state
from ..model import aero_instance
from .config import NATIVE_PD_INTEGRATORS, SimConfig
from .variants import robot_difference

__all__ = ["BACKENDS", "AERO_BACKENDS", "RunPlan", "plan_run"]

BACKENDS = ("native", "python")
"""``backend=``: ``"native"`` requires the native engine (a ValueError says why it cannot serve a
run), ``"python"`` asks for the reference loop; None lets :func:`plan_run` choose."""

AERO_BACKENDS = ("plugin", "python")
"""``aero_backend=``: where the reference loop computes the air: ``"plugin"``, the native engine
plugin ``aerobat.strip_aero`` inside the model, or ``"python"``, the readable reference
(:class:`aerobat_mj.aero.AeroForce` through MuJoCo's control callback); None: the plugin wherever
it is built and usable."""

_NOTED: set[str] = set()


def _note_once(key: str, message: str) -> None:
    if key not in _NOTED:
        _NOTED.add(key)
        print(f"aerobat_mj: {message}", file=sys.stderr)


@dataclass(frozen=True)
class RunPlan:
    """How a run is computed (see the module docstring).

    Attributes:
        engine: ``"native"`` or ``"reference"``.
        air: ``"plugin"`` (the native aero plugin), ``"python"`` (the reference callback),
            ``"model"`` (a given model's own plugin at its configured wind) or ``"none"``.
        hinges: what drives the hinges: ``"constraint plugin"`` (native exact λ), ``"servo
            plugin"`` (native servo law), ``"python constraint"`` (the Python λ), ``"servos"`` (the
            model's position servos on the gait) or ``"controller"`` (a controller's servo law).
        variant: the model variant: ``"flight"`` (native), ``"aero"``, ``"plain"`` or ``"given"``.
        member_models: given per-member models (their inertias) are used.
        reasons: why the reference loop runs (empty for the native engine).
    """

    engine: str
    air: str
    hinges: str
    variant: str
    member_models: bool = False
    reasons: tuple[str, ...] = ()

    @property
    def native(self) -> bool:
        """Whether the native engine runs."""
        return self.engine == "native"

    def as_meta(self) -> dict:
        """The plan as trajectory metadata: ``plan`` (this record) and the summary keys
        ``backend`` ("native"/"python"), ``aero_backend`` and ``constraint_backend``."""
        legacy = {"constraint plugin": "plugin", "servo plugin": "servo plugin", "python constraint": "python",
                  "servos": "servos", "controller": "none (servo torques)"}
        return {"backend": "native" if self.native else "python", "aero_backend": self.air,
                "constraint_backend": legacy[self.hinges], "plan": {**asdict(self), "reasons": list(self.reasons)}}


def _check_choice(name: str, value, choices: tuple) -> None:
    if value not in (None, *choices):
        raise ValueError(f"{name} must be one of {choices} or None, got {value!r}")


def _reference_air(cfg: SimConfig, given: list[mujoco.MjModel], aero_backend: str | None, controlled: bool) -> str:
    """Where the reference loop's air is computed (see :class:`RunPlan`); refuses combinations that
    would apply the air twice or not at all."""
    carries = [aero_instance(m) >= 0 for m in given]
    if any(carries) and not all(carries):
        raise ValueError("the given models must all carry the aerobat.strip_aero plugin or none of them")
    carries_plugin = bool(given) and all(carries)
    if cfg.aero is None:
        if carries_plugin:
            if controlled:
                return "model"
            raise ValueError("the model carries the aerobat.strip_aero plugin but aero=None: pass the plain "
                             "model (models/aerobat.xml) for a run without air")
        return "none"
    if carries_plugin:
        if aero_backend == "python":
            raise ValueError("the model carries the aerobat.strip_aero plugin, so aero_backend='python' would "
                             "apply the air twice: pass the plain model, or aero_backend='plugin'")
        if cfg.held_air_differs:
            raise ValueError("aero_update='step' (the air held over each RK4 step) runs the Python air: pass the "
                             "plain model (models/aerobat.xml), or aero_update='stage'")
        return "plugin"
    if aero_backend == "python":
        return "python"
    if cfg.held_air_differs or given:
        if aero_backend == "plugin":
            raise ValueError("aero_backend='plugin' needs the bundled model (no model given) or a model carrying "
                             "the plugin (models/aerobat_aero.xml), and aero_update='stage' with RK4")
        return "python"
    if native.available():
        return "plugin"
    if aero_backend == "plugin":
        native.require()
    native.notice_once()
    return "python"


def plan_run(cfg: SimConfig, gaits: Sequence, *, backend: str | None = None, aero_backend: str | None = None,
             models: Sequence[mujoco.MjModel | None] | None = None, controlled: bool = False) -> RunPlan:
    """The plan of a run of ``gaits`` (one per member) with settings ``cfg``.

    Args:
        backend, aero_backend: the caller's requests (:data:`BACKENDS`, :data:`AERO_BACKENDS`).
        models: None (the bundled robot) or one model (or None) per member.
        controlled: a controller runs between the engine's steps (the reference loop).

    Raises:
        ValueError: an unknown choice; ``backend="native"`` for a run it cannot serve (the message
            says why); a model/air combination that would apply the air twice or not at all.
        aerobat_mj.native.NativeUnavailableError: the plugins are asked for but not built.
    """
    _check_choice("backend", backend, BACKENDS)
    _check_choice("aero_backend", aero_backend, AERO_BACKENDS)
    given = [m for m in (models or ()) if m is not None]
    reasons: list[str] = []
    if controlled:
        reasons.append("a controller runs between the engine's steps")
    if backend == "python":
        reasons.append("backend='python' was asked for")
    if aero_backend == "python" and cfg.aero is not None:
        reasons.append("aero_backend='python' was asked for")
    if cfg.constraint == "pd" and cfg.integrator not in NATIVE_PD_INTEGRATORS:
        reasons.append(f"PD mode with {cfg.integrator!r} (the native servo law runs {NATIVE_PD_INTEGRATORS})")
    if cfg.held_air_differs:
        reasons.append("aero_update='step' with RK4 (the air held over the four stages of each step)")
    for m in given:
        why = robot_difference(m)
        if why is not None:
            reasons.append(f"a given model is not the bundled robot up to its inertias: {why}")
            break
    if not controlled:
        bad = [k for k, g in enumerate(gaits) if gait_state(g) is None]
        if bad:
            g = gaits[bad[0]]
            reasons.append(f"the native constraint plugin cannot express gait {bad[0]} (a {type(g).__name__}; see "
                           "aerobat_mj.gait.plugin_fields)")
            if backend is None and len(reasons) == 1:
                _note_once(f"gait:{type(g).__name__}", f"a {type(g).__name__} gait is not expressible by the native "
                           "constraint plugin; this run uses the Python reference loop")
    if not reasons:
        if native.available():
            return RunPlan("native", "plugin" if cfg.aero is not None else "none",
                           "constraint plugin" if cfg.constraint == "exact" else "servo plugin", "flight",
                           member_models=bool(given))
        if backend == "native":
            native.require()
        reasons.append(f"the native plugins are not available ({native.status().reason})")
    if backend == "native":
        raise ValueError(f"backend='native' cannot serve this run: {reasons[0]}; pass backend='python' or None")
    air = _reference_air(cfg, given, aero_backend, controlled)
    hinges = "controller" if controlled else ("python constraint" if cfg.constraint == "exact" else "servos")
    variant = "given" if given else ("aero" if air == "plugin" else "plain")
    return RunPlan("reference", air, hinges, variant, member_models=bool(given), reasons=tuple(reasons))
