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

import re
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from . import native
from .aero import DEFAULT_N_STRIPS
from .gait import JOINT_ORDER
from .native import layout
from .params import CLOSED_LOOP_KD, CLOSED_LOOP_KP, PAPER, PAPER_K1_DEG, PAPER_K2, PAPER_T0, PERCH_RAMP_T

native.register()  # MuJoCo is loaded: the native plugins must be registered before any model loads

__all__ = [
    "MODEL_DIR",
    "BODY_NAMES",
    "AERO_PLUGIN",
    "model_path",
    "load_model",
    "aero_model_xml",
    "aero_scene_xml",
    "GAIT_PLUGIN",
    "flight_model_xml",
    "flight_scene_xml",
    "load_flight_model",
    "gait_instance",
    "load_aero_model",
    "aero_instance",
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


AERO_PLUGIN = "aerobat.strip_aero"
"""The native aerodynamics plugin (aerobat_mj/native/strip_aero.c)."""


def model_path(scene: bool = False, aero: bool = False) -> Path:
    """Path of a bundled model file.

    ``aerobat.xml`` (plain MJCF), ``scene.xml`` (``scene=True``: sky, light, scenery, cameras), or their
    variants with the native aerodynamics plugin attached to both wings (``aero=True``:
    ``aerobat_aero.xml``, ``scene_aero.xml``).
    """
    name = ("scene" if scene else "aerobat") + ("_aero" if aero else "")
    return MODEL_DIR / f"{name}.xml"


def _aero_config(aero_model: str, n_strips: int, wind, chord: float, span: float, density: float,
                 airspeed: float | None) -> str:
    w = " ".join(f"{float(x):g}" for x in wind)
    rows = [("model", aero_model, "quasi-steady | paper (docs/REPRODUCTION.md)"),
            ("n_strips", str(int(n_strips)), "spanwise strips per wing"),
            ("wind", w, "initial air velocity, world frame, m/s (plugin_state, per simulation)"),
            ("chord", f"{chord:g}", "plate chord w_c, m (Table I)"),
            ("span", f"{span:g}", "plate span w_r, m (Table I)"),
            ("density", f"{density:g}", "air density, kg/m^3 (Table I)")]
    if airspeed is None:
        rows.append(("timestep_check", "off", "aerobat_mj sets and validates this variant's step itself"))
    else:
        rows.append(("airspeed", f"{airspeed:g}", "m/s the world's timestep must integrate stably (docs/PLUGINS.md)"))
    return "\n".join(f'        <config key="{k}" value="{v}"/>  <!-- {c} -->' for k, v, c in rows)


def aero_model_xml(plain: str | None = None, *, aero_model: str = "quasi-steady",
                   n_strips: int = DEFAULT_N_STRIPS, wind=tuple(PAPER.wind), chord: float = PAPER.wing_chord,
                   span: float = PAPER.wing_span, density: float = PAPER.air_density,
                   airspeed: float | None = None) -> str:
    """The MJCF text of ``aerobat_aero.xml``: ``plain`` (default: the bundled ``aerobat.xml``) with
    the ``aerobat.strip_aero`` plugin declared and attached to both wing bodies.

    Same bodies, joints, actuators and order as the plain file; only the extension and the two
    ``<plugin instance="aero"/>`` lines are added.  Units: m, m/s, kg/m³.

    ``airspeed`` (m/s) makes a standalone file: the plugin refuses a world whose timestep and
    integrator cannot integrate the air stably up to that airspeed (docs/PLUGINS.md).  None (the
    default) makes aerobat_mj's own variant, whose step the package sets and validates itself
    (``timestep_check="off"``).  The committed ``models/aerobat_aero.xml`` is this function's output
    with ``airspeed=15`` (a test keeps them in sync).
    """
    text = model_path().read_text() if plain is None else plain
    config = _aero_config(aero_model, n_strips, wind, chord, span, density, airspeed)
    ext = ("  <!-- the wing aerodynamics: a native MuJoCo engine plugin (aerobat_mj/native/strip_aero.c),\n"
           "       registered by `import mujoco` once aerobat-mj is installed -->\n"
           "  <extension>\n"
           f'    <plugin plugin="{AERO_PLUGIN}">\n'
           '      <instance name="aero">\n'
           f"{config}\n"
           "      </instance>\n"
           "    </plugin>\n"
           "  </extension>\n\n")
    anchor = "  <worldbody>"
    if text.count(anchor) != 1:
        raise ValueError("the plain model must have exactly one '  <worldbody>' line")
    text = text.replace(anchor, ext + anchor, 1)
    for side in ("left", "right"):
        start = text.find(f'<body name="wing_{side}"')
        if start < 0:
            raise ValueError(f"the plain model has no <body name=\"wing_{side}\">")
        end = text.index(">", start) + 1
        indent = " " * (start - text.rfind("\n", 0, start) - 1 + 2)
        text = text[:end] + f'\n{indent}<plugin instance="aero"/>' + text[end:]
    return text.replace('<mujoco model="aerobat">', '<mujoco model="aerobat with air">', 1)


def aero_scene_xml() -> str:
    """The MJCF text of ``scene_aero.xml``: ``scene.xml`` around ``aerobat_aero.xml``."""
    text = model_path(scene=True).read_text()
    if text.count('<include file="aerobat.xml"/>') != 1:
        raise ValueError("scene.xml must include aerobat.xml exactly once")
    text = text.replace('<include file="aerobat.xml"/>', '<include file="aerobat_aero.xml"/>')
    return text.replace('<mujoco model="aerobat scene">', '<mujoco model="aerobat scene with air">', 1)


GAIT_PLUGIN = "aerobat.gait_constraint"
"""The native exact constraint (aerobat_mj/native/gait_constraint.c)."""

_JOINTS = ("plunge", "mediolateral", "elbow", "feathering")


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


GAIT_PLUGIN_STATE_SIZE = layout.NSTATE
"""Numbers in the ``aerobat.gait_constraint`` plugin's per-simulation state: the gait (see
:func:`aerobat_mj.constraint.gait_state`) and the servo law's gains (8 kp, 8 inertias), laid out by
the table of :mod:`aerobat_mj.native.layout`."""

SERVO_STATE_OFFSET = layout.OFFSET["servo_kp"]
"""Where the servo law's kp (8, N·m/rad) and feed-forward inertias (8, kg·m²) start in that state."""


def _servo_gains(servo_kp, servo_kv, servo_inertia) -> dict[str, np.ndarray]:
    """The servo law's gains checked: servo_kp (8, N·m/rad, > 0), servo_kv (8, N·m·s/rad, > 0),
    servo_inertia (8, kg·m², ≥ 0, default 0), paper order."""
    gains = {}
    for name, v, positive in (("servo_kp", servo_kp, True), ("servo_kv", servo_kv, True),
                              ("servo_inertia", np.zeros(8) if servo_inertia is None else servo_inertia, False)):
        if v is None:
            raise ValueError(f"law='servo' needs {name}: eight numbers, paper order (see constraint.pd_gains)")
        a = np.asarray(v, dtype=float)
        if a.shape != (8,) or not np.all(np.isfinite(a)) or np.any(a < 0) or (positive and np.any(a <= 0)):
            raise ValueError(f"{name} must be eight finite numbers {'> 0' if positive else '>= 0'}, got {v!r}")
        gains[name] = a
    return gains


def _gait_actuators(text: str) -> str:
    """``text`` with its position servos replaced by the gait plugin's eight hinge actuators."""
    start, end = text.index("  <actuator>"), text.index("  </actuator>") + len("  </actuator>")
    rows = "\n".join(f'    <plugin name="{j}_{s}" joint="{j}_{s}" instance="gait"/>'
                      for s in ("left", "right") for j in _JOINTS)
    actuators = ("  <actuator>\n"
                 "    <!-- the exact constraint drives the eight hinges, paper order; its forces are λ, N·m.\n"
                 "         These actuators take no control input (ctrl is ignored). -->\n"
                 f"{rows}\n"
                 "  </actuator>")
    return text[:start] + actuators + text[end:]


def _gait_extension(text: str, config: list[tuple[str, str, str]]) -> str:
    """``text`` with the gait plugin's instance declared, its ``config`` rows (key, value, comment)."""
    rows = "\n".join(f'        <config key="{k}" value="{v}"/>  <!-- {c} -->' for k, v, c in config)
    ext = ("    <!-- the paper's joint-acceleration constraint: exact λ at every integrator stage\n"
           "         (aerobat_mj/native/gait_constraint.c); its config is the reset value of the\n"
           "         per-simulation gait state (plugin_state) -->\n"
           f'    <plugin plugin="{GAIT_PLUGIN}">\n'
           '      <instance name="gait">\n'
           f"{rows}\n"
           "      </instance>\n"
           "    </plugin>\n"
           "  </extension>")
    return text.replace("  </extension>", ext, 1)


def _flight_sensors(text: str, *, air: bool, servo: bool) -> str:
    """``text`` with the flight model's sensors added: the wing wrenches (with air) and the hinge
    torques (λ, or the servo law's kp·(u − θ))."""
    if air:  # the wrenches, for recording (a sensor costs one more strip integral per step)
        text = text.replace("  </sensor>", "    <!-- each wing's aerodynamic [force N, torque about the elbow N·m], world "
                            "frame, left then right -->\n"
                            '    <plugin name="wing_wrench" instance="aero"/>\n  </sensor>', 1)
    prefix, what = ("servo", "the servo torques kp·(u − θ), N·m, paper order (add −kv·θ̇ for the total)") \
        if servo else ("lambda", "the constraint torques λ, N·m, paper order")
    lam = "\n".join(f'    <actuatorfrc name="{prefix}_{j}_{s}" actuator="{j}_{s}"/>'
                     for s in ("left", "right") for j in _JOINTS)
    return text.replace("  </sensor>", f"    <!-- {what} -->\n" + lam + "\n  </sensor>", 1)


def flight_model_xml(*, k1_deg=None, frequency_hz: float = 10.0, perching: bool = False,
                     t0: float = PAPER_T0, T: float = PERCH_RAMP_T, d_deg=None, symmetry: str = "paper",
                     target: str = "closed", kp: float = CLOSED_LOOP_KP, kd: float = CLOSED_LOOP_KD,
                     feedforward: bool = True, air: bool = True, law: str = "exact",
                     servo_kp=None, servo_kv=None, servo_inertia=None, **aero) -> str:
    """The MJCF text of ``aerobat_flight.xml``: the robot with air whose hinges follow a gait exactly.

    ``aerobat_aero.xml`` with its position servos replaced by the ``aerobat.gait_constraint``
    plugin's eight hinge actuators (paper order), and the hinges undamped (Table I).  The keyword
    arguments are the plugin's config (the reset value of its per-simulation state): k1 in degrees
    (default: the paper's), the perching offset (t0 s, T s, d degrees), the target ("open" or
    "closed": the default, so that a file opened at any state converges onto the gait) and the
    closed loop's kp (1/s²), kd (1/s) and feedforward; ``aero`` goes to :func:`aero_model_xml`, and
    ``air=False`` leaves the aerodynamics out.  The committed ``models/aerobat_flight.xml`` is this with
    ``airspeed=20`` (a standalone file, see :func:`aero_model_xml`).  Integrator: RK4 at 0.2 ms (the
    converged reference of docs/REPRODUCTION.md).

    ``law="servo"`` makes the same plugin drive the hinges as PD mode's position servos instead
    (the native PD of :func:`aerobat_mj.engine.run_native`): ``servo_kp`` (8, N·m/rad) and
    ``servo_inertia`` (8, kg·m², default 0) go to its config, ``servo_kv`` (8, N·m·s/rad) becomes
    the hinges' joint damping (the servos' damping, treated implicitly), the integrator is
    implicitfast at 0.1 ms (:data:`aerobat_mj.engine.DEFAULT_PD_TIMESTEP`) and the torque sensors
    are named ``servo_<joint>`` (the servo's stiffness and feed-forward part; the damping part is
    −kv·θ̇).
    """
    if law not in ("exact", "servo"):
        raise ValueError(f"law must be 'exact' or 'servo', got {law!r}")
    servo = law == "servo"
    gains = _servo_gains(servo_kp, servo_kv, servo_inertia) if servo else None
    k1 = PAPER_K1_DEG if k1_deg is None else k1_deg
    d = PAPER_K2[1] if d_deg is None else d_deg
    if air:
        text = aero_model_xml(**aero)
    else:
        text = model_path().read_text().replace("  <worldbody>", "  <extension>\n  </extension>\n\n  <worldbody>", 1)
    text = _gait_actuators(text)
    config = [("k1", _fmt(k1), "[θ̄p θ̄m θ̄e θ̄f Ap Am Ae Af φm φe φf], degrees (eq. optimized_parameters)"),
              ("frequency", f"{frequency_hz:.17g}", "flapping frequency, Hz"),
              ("perching", "on" if perching else "off", "add the perching offset (eq. offset_trajectory)"),
              ("t0", f"{t0:.17g}", "offset start, s"), ("T", f"{T:.17g}", "offset ramp time, s"),
              ("d", _fmt(d), "offset [dp dm de df], degrees"),
              ("symmetry", symmetry, "paper: -d on the right wing; mirror: +d"),
              ("target", target, "open: θ̈_c = θ̈_r; closed: eq. optimization_2_constraints"),
              ("kp", f"{kp:.17g}", "closed-loop gain, 1/s^2"), ("kd", f"{kd:.17g}", "closed-loop gain, 1/s"),
              ("feedforward", "true" if feedforward else "false", "add θ̈_r in the closed loop")]
    if servo:
        config += [("law", "servo", "position servos on the gait (PD mode) instead of the exact λ"),
                   ("servo_kp", _fmt(gains["servo_kp"]), "servo position gains, N·m/rad, paper order"),
                   ("servo_inertia", _fmt(gains["servo_inertia"]),
                    "acceleration feed-forward inertias, kg·m², paper order")]
    text = _gait_extension(text, config)
    text = _flight_sensors(text, air=air, servo=servo)
    step = '<option timestep="0.0001" integrator="implicitfast"' if servo else '<option timestep="0.0002" integrator="RK4"'
    text = text.replace('<option timestep="0.0002" integrator="implicitfast"', step, 1)
    # Table I's hinges are undamped: the plain file keeps its soft servos' damping on the joints
    text = re.sub(r'(<joint axis="[^"]*") damping="[^"]*"', r"\1", text)
    text = re.sub(r'(<key name="[^"]*" qpos="[^"]*") ctrl="[^"]*"', r"\1", text)
    if servo:  # the servos' damping, on the hinges (implicit in the implicit integrators)
        for k, (sd, j) in enumerate((sd, j) for sd in ("left", "right") for j in _JOINTS):
            text, n = re.subn(rf'(<joint name="{j}_{sd}")', rf'\1 damping="{gains["servo_kv"][k]:.17g}"', text)
            if n != 1:
                raise RuntimeError(f"flight model: hinge {j}_{sd} not found once")
    return text.replace('<mujoco model="aerobat with air">', '<mujoco model="aerobat in flight">', 1)


def flight_scene_xml() -> str:
    """The MJCF text of ``scene_flight.xml``: ``scene.xml`` around ``aerobat_flight.xml``."""
    return aero_scene_xml().replace('<include file="aerobat_aero.xml"/>', '<include file="aerobat_flight.xml"/>') \
        .replace('<mujoco model="aerobat scene with air">', '<mujoco model="aerobat scene in flight">', 1)


def gait_instance(model: mujoco.MjModel) -> int:
    """The id of the model's ``aerobat.gait_constraint`` instance, or −1 if it has none."""
    ids = {int(model.actuator_plugin[a]) for a in range(model.nu) if model.actuator_plugin[a] >= 0}
    for i in ids:
        if model.plugin_statenum[i] == GAIT_PLUGIN_STATE_SIZE:
            return i
    return -1


def load_flight_model(**config) -> mujoco.MjModel:
    """The robot with air and the native exact constraint (see :func:`flight_model_xml`).

    Raises:
        aerobat_mj.native.NativeUnavailableError: the plugins are not built.
        ValueError: MuJoCo refused the configuration (one line naming the key and value).
    """
    native.require()
    try:
        model = mujoco.MjModel.from_xml_string(flight_model_xml(**config))
    except ValueError as err:
        lines = [ln for ln in str(err).splitlines() if "aerobat." in ln]
        raise ValueError(lines[-1] if lines else f"could not compile the flight model: {err}") from None
    AerobatIndex(model)
    return model


def aero_instance(model: mujoco.MjModel) -> int:
    """The id of the model's ``aerobat.strip_aero`` instance, or −1 if it has none."""
    for body in ("wing_left", "wing_right"):
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if b >= 0 and model.body_plugin[b] >= 0:
            return int(model.body_plugin[b])
    return -1


def load_aero_model(*, aero_model: str = "quasi-steady", n_strips: int = DEFAULT_N_STRIPS,
                    wind=tuple(PAPER.wind), chord: float = PAPER.wing_chord, span: float = PAPER.wing_span,
                    density: float = PAPER.air_density) -> mujoco.MjModel:
    """The bundled robot with the native aerodynamics plugin, configured as given.

    Raises:
        aerobat_mj.native.NativeUnavailableError: the plugin is not built (the message says why).
        ValueError: MuJoCo refused the configuration (one line naming the key and value).
    """
    native.require()
    xml = aero_model_xml(aero_model=aero_model, n_strips=n_strips, wind=wind, chord=chord, span=span,
                         density=density)
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as err:
        lines = [ln for ln in str(err).splitlines() if AERO_PLUGIN in ln]
        raise ValueError(lines[-1] if lines else f"could not compile the aero model: {err}") from None
    AerobatIndex(model)
    return model


def load_model(path: str | Path | None = None, *, scene: bool = False) -> mujoco.MjModel:
    """Compile an MJCF file into an ``MjModel``.

    Args:
        path: an MJCF file; defaults to the bundled model (or scene).
        scene: with ``path=None``, load ``scene.xml`` (sky, light, scenery, cameras).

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
