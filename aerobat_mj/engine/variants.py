"""Model variants and initial states: which compiled model a run steps, and from where.

One function makes each variant:

* :func:`native_variant`: the flight model (``aerobat_flight.xml``) whose gait plugin applies the
  exact constraint or, for PD mode, its servo law; the air in the aero plugin;
* :func:`reference_variant`: the plain or aero model prepared for the Python reference loop (inert
  servos for the exact constraint, the package's PD gains for PD mode);
* :func:`member_variants`: per-member copies of a variant carrying each given model's body
  inertial parameters (:data:`INERTIAL_FIELDS`), so that perturbed robots run on the native engine.

:func:`initial_state` is the one initial state (momentum-consistent by default) and
:func:`native_initial_states` packs it with each member's gait and wind into the full physics
states the rollout starts from.  Units: s, m, rad, kg, kg·m².
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Sequence

import mujoco
import numpy as np

from .. import native
from ..constraint import gait_state, inert_actuators, pd_gains, set_pd_gains
from ..model import (
    BODY_NAMES,
    SERVO_STATE_OFFSET,
    AerobatIndex,
    aero_instance,
    flight_model_xml,
    gait_instance,
    load_aero_model,
    load_model,
)
from ..momentum import zero_momentum_free_velocity
from .config import INTEGRATORS, SimConfig

__all__ = [
    "INERTIAL_FIELDS",
    "native_exact_model",
    "native_servo_model",
    "aero_base_model",
    "native_variant",
    "reference_variant",
    "robot_difference",
    "member_variants",
    "initial_state",
    "native_initial_states",
    "plugin_state_offset",
    "FULL_STATE",
]

FULL_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
"""The state the native engine rolls out and records (time, qpos, qvel, act, history, plugin state)."""

INERTIAL_FIELDS = ("body_mass", "body_inertia", "body_ipos", "body_iquat")
"""The body parameters a per-member model may change (kg, kg·m², m, quaternion): what the native
engine copies from each given model into its own variant."""


@functools.lru_cache(maxsize=16)
def native_exact_model(aero_model: str | None, n_strips: int) -> mujoco.MjModel:
    """The robot whose hinges the native constraint drives (``aerobat_flight.xml``), with the
    aerodynamics configured so (``aero_model=None``: no air); compiled once, callers copy it."""
    native.require()
    xml = flight_model_xml(air=False) if aero_model is None else \
        flight_model_xml(aero_model=aero_model, n_strips=n_strips)
    return mujoco.MjModel.from_xml_string(xml)


@functools.lru_cache(maxsize=16)
def native_servo_model(aero_model: str | None, n_strips: int, bandwidth_hz: float) -> mujoco.MjModel:
    """The flight model whose gait plugin runs its servo law: PD mode natively.  The gains are
    :func:`aerobat_mj.constraint.pd_gains` at ``bandwidth_hz`` (Hz) of the same robot, the gains the
    reference PD loop sets on the bundled servos; compiled once, callers copy it."""
    native.require()
    kp, kv, inertia = pd_gains(native_exact_model(aero_model, n_strips), bandwidth_hz=bandwidth_hz)
    air = {} if aero_model is None else {"aero_model": aero_model, "n_strips": n_strips}
    xml = flight_model_xml(air=aero_model is not None, law="servo", servo_kp=kp, servo_kv=kv,
                           servo_inertia=inertia, **air)
    return mujoco.MjModel.from_xml_string(xml)


@functools.lru_cache(maxsize=8)
def aero_base_model(aero_model: str, n_strips: int) -> mujoco.MjModel:
    """The bundled robot with the aero plugin configured so (compiled once; callers copy it)."""
    return load_aero_model(aero_model=aero_model, n_strips=n_strips)


def _set_options(m: mujoco.MjModel, cfg: SimConfig, *, clamp: bool) -> None:
    m.opt.timestep = cfg.timestep
    m.opt.integrator = INTEGRATORS[cfg.integrator]
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    if not clamp:
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)


def native_variant(cfg: SimConfig) -> mujoco.MjModel:
    """A private copy of the native flight model for ``cfg``: the exact constraint
    (``cfg.constraint == "exact"``) or the servo law (``"pd"``), with the aero plugin unless
    ``cfg.aero`` is None, and ``cfg``'s timestep (s) and integrator."""
    if cfg.constraint == "pd":
        m = copy.copy(native_servo_model(cfg.aero, cfg.n_strips, float(cfg.bandwidth_hz)))
    else:
        m = copy.copy(native_exact_model(cfg.aero, cfg.n_strips))
    _set_options(m, cfg, clamp=True)
    return m


def reference_variant(base: mujoco.MjModel | None, cfg: SimConfig, gains: tuple | None = None):
    """A private copy of ``base`` (default: the bundled plain model) for the Python reference loop,
    with ``cfg``'s timestep and integrator (control clamping off): the servos inert and the hinges
    undamped for the exact constraint; for PD mode the package's gains
    (:func:`aerobat_mj.constraint.pd_gains` of this model at ``cfg.bandwidth_hz``), or ``gains`` =
    (kp N·m/rad, kv N·m·s/rad), (8,) each, a controller's own servo gains.
    Returns (model, kp, kv, inertia), the gains None for the exact constraint (inertia None with
    given ``gains``)."""
    base = base if base is not None else load_model()
    m = inert_actuators(base) if cfg.constraint == "exact" else copy.copy(base)
    _set_options(m, cfg, clamp=False)
    kp = kv = inertia = None
    if cfg.constraint == "pd":
        if gains is None:
            kp, kv, inertia = pd_gains(m, bandwidth_hz=cfg.bandwidth_hz)
        else:
            kp, kv = gains
        set_pd_gains(m, kp, kv)
    return m, kp, kv, inertia


# ----------------------------------------------------------------------------
# Per-member models
# ----------------------------------------------------------------------------

_STRUCTURE = ("body_parentid", "body_pos", "body_quat", "jnt_type", "jnt_bodyid", "jnt_axis", "jnt_pos",
              "jnt_qposadr", "jnt_dofadr")


@functools.lru_cache(maxsize=1)
def _bundled() -> mujoco.MjModel:
    return load_model()


def robot_difference(model: mujoco.MjModel) -> str | None:
    """None if ``model`` is the bundled robot up to its body inertial parameters
    (:data:`INERTIAL_FIELDS`), its servo gains and hinge damping (which every variant sets itself)
    and its timestep and integrator; otherwise the first difference, as a phrase.  A model that
    carries engine plugins of its own differs (their configuration would be lost)."""
    ref = _bundled()
    if model.nplugin:
        return "it carries engine plugins of its own (their configuration is the model's)"
    for attr in ("nq", "nv", "nu", "nbody", "njnt", "nsensor"):
        if getattr(model, attr) != getattr(ref, attr):
            return f"its {attr} is {getattr(model, attr)}, the bundled robot's {getattr(ref, attr)}"
    names = [model.body(i).name for i in range(model.nbody)]
    if names != [ref.body(i).name for i in range(ref.nbody)]:
        return f"its bodies are {names}"
    for f in _STRUCTURE:
        if not np.array_equal(getattr(model, f), getattr(ref, f)):
            return f"its {f} differs from the bundled robot's"
    for f in ("gravity", "wind", "magnetic", "density", "viscosity"):
        if not np.array_equal(getattr(model.opt, f), getattr(ref.opt, f)):
            return f"its opt.{f} is {getattr(model.opt, f)}"
    return None


def member_variants(variant: mujoco.MjModel, given: Sequence[mujoco.MjModel | None]) -> list[mujoco.MjModel]:
    """One model per member: ``variant`` itself where ``given`` is None, else a copy of it carrying
    that given model's body inertial parameters (:data:`INERTIAL_FIELDS`, matched by body name).
    Members that share a given model share its variant.  Every given model must be the bundled
    robot up to those (:func:`robot_difference`)."""
    out, made = [], {}
    for g in given:
        if g is None:
            out.append(variant)
            continue
        if id(g) not in made:
            m = copy.copy(variant)
            for name in BODY_NAMES:
                bv = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
                bg = mujoco.mj_name2id(g, mujoco.mjtObj.mjOBJ_BODY, name)
                for f in INERTIAL_FIELDS:
                    getattr(m, f)[bv] = getattr(g, f)[bg]
            made[id(g)] = m
        out.append(made[id(g)])
    return out


# ----------------------------------------------------------------------------
# Initial states
# ----------------------------------------------------------------------------

def initial_state(model: mujoco.MjModel, gait, initial=None, t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Initial (qpos, qvel).

    Args:
        model: the Aerobat model (its masses enter the momentum solve).
        gait: gives θ_c(t0), θ̇_c(t0) for the hinges (rad, rad/s).
        initial: ``"momentum"`` (default): torso upright at [0, 0, 1] m, hinges
            on the gait, and torso velocities chosen so that the system CoM is
            at rest and Π(0) = 0; ``"rest"``: the same pose with the torso at
            rest (Π(0) ≠ 0); or a mapping with ``qpos`` (15,) and ``qvel``
            (14,) taken as given.
        t0: the time at which the gait is evaluated, s.
    """
    ix = AerobatIndex(model)
    if initial is None:
        initial = "momentum"
    if isinstance(initial, dict):
        try:
            qpos = np.array(initial["qpos"], dtype=float)
            qvel = np.array(initial["qvel"], dtype=float)
        except KeyError as err:
            raise ValueError(f"initial state mapping needs 'qpos' and 'qvel', missing {err}") from None
        if qpos.shape != (model.nq,) or qvel.shape != (model.nv,):
            raise ValueError(f"initial qpos/qvel must have shapes ({model.nq},)/({model.nv},), "
                             f"got {qpos.shape}/{qvel.shape}")
        if not (np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel))):
            raise ValueError("initial qpos/qvel contain NaN or inf")
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        return qpos, qvel
    if initial not in ("momentum", "rest"):
        raise ValueError(f"initial must be 'momentum', 'rest' or a dict with qpos/qvel, got {initial!r}")
    th, thd, _ = gait(t0)
    qpos = model.qpos0.copy()
    qpos[0:3] = [0.0, 0.0, 1.0]
    qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
    ix.set_joints(qpos, th)
    qvel = np.zeros(model.nv)
    ix.set_joint_rates(qvel, thd)
    if initial == "momentum":
        d = mujoco.MjData(model)
        d.qpos[:] = qpos
        mujoco.mj_fwdPosition(model, d)
        qvel[ix.free_dof] = zero_momentum_free_velocity(model, d, thd, ix)
    return qpos, qvel


def plugin_state_offset(m: mujoco.MjModel) -> int:
    """Where ``plugin_state`` starts in a full physics state of ``m`` (after time, qpos, qvel, act
    and history)."""
    S = mujoco.mjtState
    return int(mujoco.mj_stateSize(m, S.mjSTATE_TIME | S.mjSTATE_QPOS | S.mjSTATE_QVEL | S.mjSTATE_ACT
                                   | S.mjSTATE_HISTORY))


def native_initial_states(models: Sequence[mujoco.MjModel], gaits: Sequence, winds: np.ndarray,
                          inits: Sequence, *, aero: bool, servo: Sequence[tuple] | None = None) -> np.ndarray:
    """(nsim, nstate) full physics states of the flight models (one per member): member k's initial
    qpos/qvel (:func:`initial_state` on its own model), its gait as the constraint plugin's state,
    (``aero``) its wind (m/s) as the aero plugin's, and (``servo``) its servo law's gains
    (kp N·m/rad, inertia kg·m², paper order) where they differ from the model's configured ones."""
    m0 = models[0]
    gadr = int(m0.plugin_stateadr[gait_instance(m0)])
    aadr = int(m0.plugin_stateadr[aero_instance(m0)]) if aero else None
    x0 = np.empty((len(gaits), mujoco.mj_stateSize(m0, FULL_STATE)))
    datas: dict[int, mujoco.MjData] = {}
    cache: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}  # members sharing model, gait, start
    for k, g in enumerate(gaits):
        m = models[k]
        st = gait_state(g)
        if st is None:
            raise ValueError(f"gait {k} ({type(g).__name__}) cannot be expressed by the native constraint "
                             "plugin (see aerobat_mj.gait.plugin_fields); run it with backend='python'")
        d = datas.get(id(m))
        if d is None:
            d = datas[id(m)] = mujoco.MjData(m)
        mujoco.mj_resetData(m, d)
        d.plugin_state[gadr:gadr + st.size] = st
        if servo is not None and servo[k] is not None:
            kp, inertia = servo[k]
            d.plugin_state[gadr + SERVO_STATE_OFFSET:gadr + SERVO_STATE_OFFSET + 8] = kp
            d.plugin_state[gadr + SERVO_STATE_OFFSET + 8:gadr + SERVO_STATE_OFFSET + 16] = inertia
        if aadr is not None:
            d.plugin_state[aadr:aadr + 3] = winds[k]
        key = (id(m), id(g), id(inits[k]))
        if key not in cache:
            cache[key] = initial_state(m, g, inits[k])
        d.qpos[:], d.qvel[:] = cache[key]
        mujoco.mj_getState(m, d, x0[k], FULL_STATE)
    return x0
