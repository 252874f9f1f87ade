"""Strip-integrated quasi-steady aerodynamics of the wing plates (paper Section II-B).

Pure numpy.  Units: m, m/s, rad/s, N, N·m; angles of attack in **degrees** where
the lift and drag fits take them (eq. ``drag_lift_coefficients``).

Each wing plate (span w_r along e_r = z_W, chord w_c along e_c = x_W) is cut
into ``n_strips`` spanwise strips at midpoints r̂_k = (k + ½)/N.  Strip k's
force acts at the quarter-chord point l_f(r̂) = r̂·w_r·e_r + 0.25·w_c·e_c
(eq. ``aerodynamic_formulation_2``) and its area is w_c·w_r/N.  The airfoil
velocity v_w is the strip point's velocity relative to the air,
v_w = v_point − v_air.

Two readings of the paper's equations are offered (``model=``):

``"quasi-steady"`` (default)
    The blade-element form: v_w is projected onto the chord–normal plane
    (spanwise flow makes no lift), the angle of attack is folded into the fit's
    range α = atan2(|e_n·v_w|, |e_c·v_w|) ∈ [0°, 90°], drag acts along −v_w and
    lift perpendicular to v_w, on the side that opposes the plate's normal
    motion.  A translating plate then always receives zero or negative power.
``"paper"``
    eq. ``aerodynamic_formulation_2`` literally: α = atan2(e_n·v_w, e_c·v_w)
    signed in (−180°, 180°], |v_w|² with the full velocity, force
    f_l·e_n − f_d·sgn(e_c·v_w)·e_c.  Outside α ∈ [0°, 90°] the fits are
    extrapolated and the force can inject energy.

Left wing: {e_c, e_n, e_r} = {x_W, −y_W, z_W}; the right wing is its mirror
image: {x_W, +y_W, z_W}.
"""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import mujoco
import numpy as np

from .coefficients import drag_coefficient, lift_coefficient
from .params import DEFAULT_N_STRIPS, MAX_N_STRIPS, PAPER, AerobatParams

__all__ = [
    "AERO_MODELS",
    "DEFAULT_N_STRIPS",
    "MAX_N_STRIPS",
    "check_strips",
    "lift_coefficient",
    "drag_coefficient",
    "wing_wrench",
    "wing_wrench_batch",
    "strip_points",
    "AeroForce",
    "aero_callback",
    "control_callback",
    "CallbackBusyError",
    "ensure_callback_free",
]


_DEG = 180.0 / np.pi


def _check_model(model: str) -> None:
    if model not in AERO_MODELS:
        raise ValueError(f"aero model must be one of {AERO_MODELS}, got {model!r}")


def check_strips(n_strips) -> int:
    """``n_strips`` as an int in [1, :data:`MAX_N_STRIPS`] (None: :data:`DEFAULT_N_STRIPS`); a one-line
    ValueError naming the value and the range otherwise."""
    n = DEFAULT_N_STRIPS if n_strips is None else n_strips
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_N_STRIPS:
        raise ValueError(f"n_strips must be an integer in [1, {MAX_N_STRIPS}] (strips per wing), got {n_strips!r}")
    return int(n)


_check_strips = check_strips


def _finite(name: str, value, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array, got {value!r}") from None
    k = len(shape_tail)
    if arr.ndim < k or arr.shape[arr.ndim - k:] != shape_tail:
        raise ValueError(f"{name} must have trailing shape {shape_tail}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    return arr


def _side_sign(side) -> np.ndarray:
    """+1 for 'left', −1 for 'right': e_n = −sign·y_W."""
    s = np.asarray(side)
    if s.dtype.kind in "US":
        bad = ~np.isin(s, ["left", "right"])
        if np.any(bad):
            raise ValueError(f"side must be 'left' or 'right', got {np.unique(s[bad]).tolist()}")
        return np.where(s == "left", 1.0, -1.0)
    v = s.astype(float)
    if not np.all(np.isin(v, [1.0, -1.0])):
        raise ValueError("side must be 'left'/'right' or +1/−1")
    return v


def strip_radii(n_strips: int | None = None, params: AerobatParams = PAPER) -> np.ndarray:
    """Spanwise positions r̂_k·w_r of the N midpoint strips, (N,), m."""
    n = _check_strips(n_strips)
    return (np.arange(n) + 0.5) / n * params.wing_span


def strip_points(n_strips: int | None = None, params: AerobatParams = PAPER) -> np.ndarray:
    """Strip force points l_f(r̂_k) = r̂_k·w_r·e_r + 0.25·w_c·e_c in the wing frame, (N, 3), m."""
    r = strip_radii(n_strips, params)
    pts = np.zeros((r.size, 3))
    pts[:, 0] = 0.25 * params.wing_chord
    pts[:, 2] = r
    return pts


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (cheaper than np.cross for small arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _quasi_steady(a, b, A, Bv, r, q):
    """The blade-element reading (see the module docstring): strip forces (fa along e_c, fb along e_n),
    N, from the airfoil velocity's chordwise and normal components a, b (…, N), m/s; q = ½ρ·strip area."""
    v2 = a * a + b * b
    alpha = np.arctan2(np.abs(b), np.abs(a)) * _DEG
    L = q * v2 * lift_coefficient(alpha)
    D = q * v2 * drag_coefficient(alpha)
    speed = np.sqrt(v2)
    inv = 1.0 / np.where(speed > 0.0, speed, np.inf)
    ua, ub = a * inv, b * inv
    sab = np.sign(b) * np.where(ua >= 0.0, 1.0, -1.0)
    # lift ⟂ v_w in the (e_c, e_n) plane, its e_n part opposing the normal motion; drag along −v_w.
    fa = (L * sab) * ub - D * ua
    fb = -(L * sab) * ua - D * ub
    return fa, fb


def _paper(a, b, A, Bv, r, q):
    """eq. ``aerodynamic_formulation_2`` literally (see the module docstring): the full |v_w|² of the
    strip velocity A + r·Bv, the signed α, the fits extrapolated outside [0°, 90°]."""
    v2 = ((A * A).sum(-1)[..., None] + 2.0 * r * (A * Bv).sum(-1)[..., None]
          + r * r * (Bv * Bv).sum(-1)[..., None])
    alpha = np.arctan2(b, a) * _DEG
    fa = -q * v2 * drag_coefficient(alpha) * np.sign(a)
    fb = q * v2 * lift_coefficient(alpha)
    return fa, fb


READINGS = {"quasi-steady": _quasi_steady, "paper": _paper}
"""The readings of the paper's aerodynamics by name: ``reading(a, b, A, Bv, r, q) -> (fa, fb)``, the
strip forces along e_c and e_n (…, N).  A new reading is one function here and its mirror in the
native plugin (aerobat_mj/native/strip_aero.c); every other place reads the names from here."""

AERO_MODELS = tuple(READINGS)
"""The readings' names (see the module docstring): the registry the CLI's ``--aero`` choices, the
native plugin's ``model`` config and the engine's ``aero`` argument come from."""


def _wrench_kernel(R, v0, w, sign, wind, model, r, c, q):
    """The strip integral, vectorised over a leading batch shape.

    The strip points are l_k = c·e_c + r_k·e_r, so each strip's airfoil
    velocity is affine in r_k: v_w,k = A + r_k·B with A = v0 + c·(ω×e_c) − v_air
    and B = ω×e_r.  Every per-strip quantity is then a (…, N) array of scalars.

    Args:
        R (…, 3, 3) world ← wing; v0, w, wind (…, 3); sign (…,) (+1 left);
        model str; r (N,) strip radii, m; c chordwise lever, m; q = ½ρ·strip area.
    Returns:
        force (…, 3) N and torque about the wing origin (…, 3) N·m, world frame;
        plus per-strip (fa, fb) components along e_c and e_n (…, N), N.
    """
    ec = R[..., :, 0]
    ey = R[..., :, 1]
    er = R[..., :, 2]
    en = -sign[..., None] * ey
    A = v0 + c * _cross(w, ec) - wind
    Bv = _cross(w, er)
    a = (A * ec).sum(-1)[..., None] + r * (Bv * ec).sum(-1)[..., None]
    b = (A * en).sum(-1)[..., None] + r * (Bv * en).sum(-1)[..., None]
    fa, fb = READINGS[model](a, b, A, Bv, r, q)
    Fa, Fb = fa.sum(-1), fb.sum(-1)
    Ma, Mb = (fa * r).sum(-1), (fb * r).sum(-1)
    force = Fa[..., None] * ec + Fb[..., None] * en
    # Σ l_k × F_k with e_c×e_n = −s·z_W, e_r×e_c = y_W, e_r×e_n = s·x_W
    s = sign[..., None]
    torque = -(s * c) * Fb[..., None] * er + Ma[..., None] * ey + s * Mb[..., None] * ec
    return force, torque, fa, fb


def wing_wrench_batch(rotation, origin, velocity, angular_velocity, side, *, wind=PAPER.wind,
                      model: str = "quasi-steady", n_strips: int | None = None,
                      params: AerobatParams = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`wing_wrench` over leading batch axes.

    Args:
        rotation: (…, 3, 3) wing-frame rotation matrices (world ← wing).
        origin: (…, 3) elbow points, world frame, m (the torque is taken about it).
        velocity: (…, 3) world-frame velocity of the wing frame at ``origin``, m/s.
        angular_velocity: (…, 3) world-frame angular velocity of the wing, rad/s.
        side: (…,) of 'left'/'right' (or +1/−1), broadcastable.
        wind: (3,) or (…, 3) air velocity in the world frame, m/s.
        model: 'quasi-steady' or 'paper' (see the module docstring).
        n_strips: spanwise strips (default :data:`DEFAULT_N_STRIPS`).

    Returns:
        (force (…, 3) in N, torque about origin (…, 3) in N·m), world frame.
    """
    _check_model(model)
    n = _check_strips(n_strips)
    R = _finite("rotation", rotation, (3, 3))
    batch = R.shape[:-2]
    o = _finite("origin", origin, (3,))
    v = _finite("velocity", velocity, (3,))
    w = _finite("angular_velocity", angular_velocity, (3,))
    for name, arr in (("origin", o), ("velocity", v), ("angular_velocity", w)):
        if arr.shape[:-1] != batch:
            raise ValueError(f"{name} must have shape {batch + (3,)} to match rotation, got {arr.shape}")
    wnd = np.broadcast_to(_finite("wind", wind, (3,)), batch + (3,))
    sgn = np.broadcast_to(_side_sign(side), batch).astype(float)
    r = strip_radii(n, params)
    q = 0.5 * params.air_density * params.wing_area / n
    f, t, _, _ = _wrench_kernel(R, v, w, sgn, wnd, model, r, 0.25 * params.wing_chord, q)
    return f, t


def wing_wrench(rotation, origin, velocity, angular_velocity, side, *, wind=PAPER.wind,
                model: str = "quasi-steady", n_strips: int | None = None,
                params: AerobatParams = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """Aerodynamic force and torque on one wing plate, integrated over its span.

    Args:
        rotation: the wing frame's 3×3 world rotation matrix (world ← wing).
        origin: the elbow point (the wing frame's origin), world frame, m.
        velocity: world-frame linear velocity of the wing frame at ``origin``, m/s.
        angular_velocity: world-frame angular velocity of the wing, rad/s.
        side: 'left' or 'right'.
        wind: air velocity in the world frame, m/s (paper: [−2, 0, 0]).
        model: 'quasi-steady' (default) or 'paper'.
        n_strips: spanwise strips (default :data:`DEFAULT_N_STRIPS`).

    Returns:
        (force, torque): world-frame force (N) and torque about ``origin`` (N·m).

    Raises:
        ValueError: wrong shapes, NaN/inf inputs (the message names the input),
            an unknown ``side`` or ``model``, or a bad ``n_strips``.
    """
    for name, x, shape in (("rotation", rotation, (3, 3)), ("origin", origin, (3,)),
                           ("velocity", velocity, (3,)), ("angular_velocity", angular_velocity, (3,))):
        if np.shape(x) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {np.shape(x)}")
    if not isinstance(side, str) or side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return wing_wrench_batch(rotation, origin, velocity, angular_velocity, side, wind=wind,
                             model=model, n_strips=n_strips, params=params)


# ----------------------------------------------------------------------------
# MuJoCo glue: wing wrenches from MjData fields, written into xfrc_applied.
# ----------------------------------------------------------------------------

def _address(obj) -> int:
    """The address of the C struct behind a MuJoCo ``MjModel``/``MjData`` wrapper (``id`` if it has none)."""
    return int(getattr(obj, "_address", id(obj)))


def _check_body_ids(model: mujoco.MjModel, ids: np.ndarray, root: int) -> None:
    """Raise ValueError unless the wing bodies ``ids`` and their tree ``root`` are valid rows of ``model``."""
    nb = int(model.nbody)
    bad = [int(i) for i in (*np.asarray(ids).tolist(), root) if not 0 <= int(i) < nb]
    if bad or nb < 3:
        raise ValueError(f"model has {nb} bodies but the wing ids/root are {np.asarray(ids).tolist()}/{root}: "
                         "it is not an Aerobat model; load it with aerobat_mj.model.load_model()")


def _check_data(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Raise ValueError unless ``data`` has the shapes of an MjData of ``model``."""
    want = {"qpos": (model.nq,), "qvel": (model.nv,), "qfrc_applied": (model.nv,),
            "xfrc_applied": (model.nbody, 6), "xmat": (model.nbody, 9), "cvel": (model.nbody, 6)}
    for name, shape in want.items():
        got = getattr(data, name).shape
        if got != shape:
            raise ValueError(f"data.{name} has shape {got}, the model needs {shape}: "
                             "pass the MjData made for this model (mujoco.MjData(model))")


class AeroForce:
    """The aerodynamic load of both wings, as a MuJoCo control-stage hook: the readable reference
    of the native plugin ``aerobat.strip_aero``, which matches it to round-off
    (tests/test_plugin.py).

    Called with ``(model, data)`` it reads the wings' poses and velocities
    (``xmat``, ``xpos``, ``xipos``, ``cvel``, ``subtree_com``: all valid in
    the control callback), and writes each wing's wrench, referred to its
    centre of mass as MuJoCo expects, into ``data.xfrc_applied``.  The last
    wrenches are kept in ``force`` and ``torque`` (world frame, about the
    elbows) for logging.

    Args:
        model: the Aerobat ``MjModel``.
        wind: air velocity in the world frame, m/s.
        aero_model: 'quasi-steady' or 'paper'.
        n_strips: spanwise strips per wing.
        params: the plate geometry and air density.
    """

    def __init__(self, model: mujoco.MjModel, *, wind=PAPER.wind, aero_model: str = "quasi-steady",
                 n_strips: int | None = None, params: AerobatParams = PAPER) -> None:
        _check_model(aero_model)
        self.n_strips = check_strips(n_strips)
        self.aero_model = aero_model
        self.wind = _finite("wind", wind, (3,)).reshape(3).copy()
        self.params = params
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("wing_left", "wing_right")]
        if min(ids) < 0:
            raise ValueError("model has no bodies 'wing_left' and 'wing_right'")
        self.body_ids = np.array(ids)
        self.root = int(model.body_rootid[ids[0]])
        self.sign = np.array([1.0, -1.0])
        self.r = strip_radii(self.n_strips, params)
        self.c = 0.25 * params.wing_chord
        self.q = 0.5 * params.air_density * params.wing_area / self.n_strips
        self.force = np.zeros((2, 3))
        self.torque = np.zeros((2, 3))
        _check_body_ids(model, self.body_ids, self.root)
        self._model_addr = _address(model)
        self._nbody = int(model.nbody)

    def wrench_from_fields(self, xmat, xpos, xipos, cvel, subtree_com, wind=None):
        """Wing wrenches from MjData-shaped fields with any leading batch shape.

        Args: xmat (…, nbody, 9), xpos/xipos (…, nbody, 3), cvel (…, nbody, 6),
        subtree_com (…, nbody, 3); wind (3,) or (…, 3).
        Returns: (force, torque_about_elbow, xfrc) for the two wings, shapes
        (…, 2, 3), (…, 2, 3), (…, 2, 6); xfrc is referred to each wing's CoM.
        """
        ids = self.body_ids
        R = xmat[..., ids, :].reshape(xmat.shape[:-2] + (2, 3, 3))
        o = xpos[..., ids, :]
        w = cvel[..., ids, 0:3]
        vc = cvel[..., ids, 3:6]
        com = subtree_com[..., self.root, :][..., None, :]
        v0 = vc + _cross(w, o - com)
        wind = self.wind if wind is None else np.asarray(wind, dtype=float)
        if wind.ndim > 1:
            wind = wind[..., None, :]
        sign = np.broadcast_to(self.sign, R.shape[:-2])
        f, t, _, _ = _wrench_kernel(R, v0, w, sign, wind, self.aero_model, self.r, self.c, self.q)
        t_com = t + _cross(o - xipos[..., ids, :], f)
        return f, t, np.concatenate([f, t_com], axis=-1)

    def owns(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """True if ``(model, data)`` are this hook's model and an MjData of that model's shape.

        MuJoCo's control callback is process-global, so it also fires for any
        other model's ``mj_forward`` in the process; the hook acts only on the
        model it was made for (compared by the address of the underlying
        ``mjModel``), and only on data whose ``xfrc_applied`` has that model's
        row count.
        """
        return _address(model) == self._model_addr and data.xfrc_applied.shape[0] == self._nbody

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Write both wings' wrenches into ``data.xfrc_applied``; foreign (model, data) are left alone."""
        if not self.owns(model, data):
            return
        f, t, xfrc = self.wrench_from_fields(data.xmat, data.xpos, data.xipos, data.cvel, data.subtree_com)
        data.xfrc_applied[self.body_ids] = xfrc
        self.force[:], self.torque[:] = f, t

    def measure(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """The wings' wrenches at ``data``'s current kinematics, without applying them.

        For recording what the native plugin applies (it computes the same integral at the same
        state); ``data.xfrc_applied`` is not touched.  Returns views of ``force`` and ``torque``
        (2, 3): world frame, N and N·m about the elbows.
        """
        f, t, _ = self.wrench_from_fields(data.xmat, data.xpos, data.xipos, data.cvel, data.subtree_com)
        self.force[:], self.torque[:] = f, t
        return self.force, self.torque


class CallbackBusyError(RuntimeError):
    """Another MuJoCo control callback is installed in this process."""


_CALLBACK_LOCK = threading.Lock()


def _busy() -> CallbackBusyError:
    return CallbackBusyError(
        "a MuJoCo control callback is already installed; MuJoCo callbacks are process-global, "
        "so run one simulate() at a time per process (use simulate_batch for many)"
    )


def ensure_callback_free(*, batch: bool = False) -> None:
    """Raise :class:`CallbackBusyError` if a MuJoCo control callback is installed.

    With ``batch=True`` (the check of :func:`aerobat_mj.batch.simulate_batch`)
    only a Python callback counts: ``mujoco.batch`` accepts C function
    pointers (ctypes) but refuses Python functions, which it would otherwise
    find only after the batch's set-up.
    """
    cb = mujoco.get_mjcb_control()
    if cb is None:
        return
    if not batch:
        raise _busy()
    if not isinstance(cb, ctypes._CFuncPtr):
        raise CallbackBusyError(
            "a Python MuJoCo control callback is installed (a simulate() running, or your own "
            "mujoco.set_mjcb_control), and mujoco.batch accepts only C callbacks: run simulate_batch "
            "after it has finished, or uninstall it with mujoco.set_mjcb_control(None)")


@contextmanager
def control_callback(*hooks, model: mujoco.MjModel | None = None,
                     data: mujoco.MjData | None = None) -> Iterator[None]:
    """Install ``hooks`` as MuJoCo's (process-global) control callback, in order.

    Each hook is called as ``hook(model, data)`` at every ``mj_forward``, hence
    at every RK4 stage.  The callback is always uninstalled on exit, and a
    second installation while one is active raises :class:`CallbackBusyError`
    instead of silently replacing it.

    MuJoCo calls the one callback for *every* ``mj_forward`` in the process
    (another model's, a user's ``progress`` callback's).  Given ``model``
    and/or ``data``, the hooks run only when MuJoCo calls back with those very
    structs (compared by the address of the underlying ``mjModel``/``mjData``,
    one integer comparison each) and do nothing otherwise; ``data`` is checked
    once here to have ``model``'s shapes.  The hooks of this package
    (:class:`AeroForce`, :class:`aerobat_mj.constraint.ExactConstraint`) also
    ignore every model but their own.

    Raises:
        CallbackBusyError: a callback is already installed.
        ValueError: ``data`` does not have ``model``'s shapes.
    """
    if model is not None and data is not None:
        _check_data(model, data)
    if not _CALLBACK_LOCK.acquire(blocking=False):
        raise _busy()
    if mujoco.get_mjcb_control() is not None:
        _CALLBACK_LOCK.release()
        raise _busy()
    ma = _address(model) if model is not None else None
    da = _address(data) if data is not None else None
    try:
        if ma is None and da is None and len(hooks) == 1:
            mujoco.set_mjcb_control(hooks[0])
        else:
            def _run(m, d):
                if (ma is not None and _address(m) != ma) or (da is not None and _address(d) != da):
                    return
                for h in hooks:
                    h(m, d)
            mujoco.set_mjcb_control(_run)
        yield
    finally:
        mujoco.set_mjcb_control(None)
        _CALLBACK_LOCK.release()


@contextmanager
def aero_callback(model: mujoco.MjModel, *, wind=PAPER.wind, aero_model: str = "quasi-steady",
                  n_strips: int | None = None, params: AerobatParams = PAPER,
                  data: mujoco.MjData | None = None) -> Iterator[AeroForce]:
    """``with aero_callback(model) as aero:`` — apply the wing aerodynamics at every stage.

    Yields the :class:`AeroForce` hook (its ``force``/``torque`` hold the last
    wrenches).  It acts on ``model`` only (any MjData of it, or only ``data``
    if given); other models' ``mj_forward`` calls get no forces.  The
    callback is uninstalled on exit, even on error.
    """
    hook = AeroForce(model, wind=wind, aero_model=aero_model, n_strips=n_strips, params=params)
    # the hook itself ignores other models (AeroForce.owns), so without ``data`` it is installed bare
    with control_callback(hook, data=data):
        yield hook
