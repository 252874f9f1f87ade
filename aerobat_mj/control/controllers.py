"""The perching controllers (paper Section V and docs/CONTROL.md).

:class:`JointPID` is the paper's "simple PID controller to track these target
trajectories", with kp = kd = 0.0012 and ki = 0.006.  The paper does not say
what it measures or actuates; this reading is the one its equations leave:

* it **measures** the hinge angles θ and rates θ̇ (paper order);
* it **actuates** the motor torques u_m of eq. eom_summary (B_m u_m, one torque
  per hinge), replacing the joint-acceleration constraint that made u_m
  "irrelevant" during the optimisations;
* it **tracks** θ_r(t), the optimised gait k1 with the optimised perching
  offset k2 superimposed (eq. desired_trajectory + eq. offset_trajectory):
  u_m = kp·(θ_r − θ) + kd·(θ̇_r − θ̇) + ki·∫(θ_r − θ) dt, in N·m with θ in rad.

The PID is realised through the model's own position servos, with servo
gains (kp, kd) and the command θ_r + (kd/kp)·θ̇_r + (ki/kp)·∫e, which gives
exactly the PID torque; the servo damping is then integrated implicitly
(``implicitfast``, :func:`aerobat_mj.control.runs.simulate_controlled`).  An
explicit PID is numerically unstable in this model: a hinge's inertia can drop
to ~4e-9 kg·m², so kd/I reaches ~3e5 s⁻¹.  The integral advances once per step.
Units: s, rad, N·m.

:class:`PerchingAttitudeController` is the controller that lands the
manoeuvre: it stops the flapping at t0, sweeps the wings into a parachute pose
whose aerodynamic trim is the rolled-over torso, aims the flip with a
wingbeat-phase feed-forward and holds the attitude with a 1 kHz feedback law
through inertial (gimbal) and aerodynamic joint combinations (docs/CONTROL.md).

The controller protocol :func:`~aerobat_mj.control.runs.simulate_controlled`
drives: ``reference`` (a gait), ``kp``/``kd`` (servo gains, scalars or (8,)),
``reset()``, ``command(t, θ)`` (servo command, rad) and ``advance(t, θ, dt)``;
optionally ``observe(t, qpos, qvel)``, ``target(t)`` and ``ki``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np

from ..constraint import pd_command, pd_gains
from ..gait import FlappingGait, PhaseShiftedGait, flapping_of, smoothstep  # noqa: F401 - PhaseShiftedGait: its former home
from ..model import AerobatIndex, load_model
from ..momentum import momentum_connection
from ..params import PAPER_T0, PID_PAPER_GAINS
from ..so3 import quat_to_mat, rotvec_to_mat

__all__ = [
    "JointPID",
    "PID_PAPER_GAINS",
    "PerchingAttitudeController",
    "AttitudeParams",
    "PHASE_TABLE",
    "sym",
    "anti",
]



@dataclass
class JointPID:
    """Per-hinge PID torques tracking a reference gait (see the module docstring)."""

    reference: object
    kp: float = PID_PAPER_GAINS["kp"]
    kd: float = PID_PAPER_GAINS["kd"]
    ki: float = PID_PAPER_GAINS["ki"]

    def __post_init__(self) -> None:
        for name in ("kp", "kd", "ki"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"PID gain {name} must be a finite non-negative number, got {v!r}")
        if not callable(self.reference):
            raise ValueError("reference must be a gait: reference(t) -> (θ, θ̇, θ̈)")
        self.integral = np.zeros(8)

    def reset(self) -> None:
        self.integral[:] = 0.0

    def torque(self, t: float, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """u_m (8,), N·m, at time t for the given joint state (integral as accumulated so far)."""
        th_r, thd_r, _ = self.reference(t)
        return self.kp * (th_r - theta) + self.kd * (thd_r - theta_dot) + self.ki * self.integral

    def command(self, t: float, theta: np.ndarray) -> np.ndarray:
        """The position-servo command that realises :meth:`torque` with servo gains (kp, kd), rad.

        A servo with gains (kp, kd) exerts kp·(ctrl − θ) − kd·θ̇; with
        ctrl = θ_r + (kd/kp)·θ̇_r + (ki/kp)·∫e that is exactly the PID torque.
        """
        th_r, thd_r, _ = self.reference(t)
        if self.kp == 0:
            raise ValueError("command() needs kp > 0 (the servo realisation divides by kp)")
        return th_r + (self.kd / self.kp) * thd_r + (self.ki / self.kp) * self.integral

    def advance(self, t: float, theta: np.ndarray, dt: float) -> None:
        """Accumulate ∫(θ_r − θ) over a step of dt (s) that starts at t (rectangle rule)."""
        self.integral += (self.reference(t)[0] - theta) * dt


# --------------------------------------------------------------------------
# The attitude controller: stop flapping, flip, catch and hold
# --------------------------------------------------------------------------

def sym(v4) -> np.ndarray:
    """(8,) joint vector with the same (mirror-symmetric) value on both wings, paper order."""
    v = np.asarray(v4, dtype=float)
    return np.concatenate([v, v])


def anti(v4) -> np.ndarray:
    """(8,) joint vector +v on the left, −v on the right: antisymmetric, it rolls/yaws the torso."""
    v = np.asarray(v4, dtype=float)
    return np.concatenate([v, -v])


PHASE_TABLE = ((0.000000, -1.4489), (0.062500, -1.5256), (0.125000, -1.4128), (0.187500, -1.0675), (0.203125, -0.8967), (0.218750, -0.6460), (0.234375, -0.3400), (0.250000, 0.0584), (0.312500, 0.3671), (0.375000, 0.3654), (0.437500, 0.3363), (0.500000, 0.2832), (0.562500, 0.2447), (0.625000, 0.2428), (0.687500, 0.1495), (0.750000, 0.0173), (0.812500, -0.2422), (0.875000, -0.6679), (0.937500, -1.1156))
"""Feed-forward roll trim (symmetric feathering, rad) against the wingbeat phase at t0 (fraction of a beat).

Calibrated offline with the model (``python scripts/control_study.py --calibrate``): for
each phase, the feathering offset at which the uncontrolled flip of the nominal
scenario lands at a roll of −163° relative to t0, 0.15 s after t0.  The torso
pitches by ~100° within every wingbeat, so "inverted relative to t0" points in a
direction that depends strongly on the phase at t0; this table aims the flip there.
"""


@dataclass(frozen=True)
class AttitudeParams:
    """Settings of :class:`PerchingAttitudeController`.

    Joint offsets are 4-vectors [p, m, e, f] (plunge, mediolateral, elbow,
    feathering), rad, added to the gait's mean angles symmetrically (same angle
    on both wings: ``sym``) or antisymmetrically (+ left, − right: ``anti``).
    Times are s after t0; rates rad/s; gains as documented.

    Attributes:
        roll_sign: direction of the flip, −1 (default, as ``RollTarget(sign=-1)``) or +1.
        sweep: antisymmetric mediolateral sweep of the stopped wings, rad (π/2: one
            wing forward, one back, so the wing line lies along the torso's x axis).
        t_stop: the flapping amplitude ramps to zero (C² smoothstep) over [t0, t0 + t_stop].
        flip_sym, flip_anti: pose offsets reached at t0 + t_stop (besides the sweep).
        t_hold, t_blend: blend from the flip pose to the hold pose over [t_hold, t_hold + t_blend].
        hold_sym, hold_anti: pose offsets of the hold.
        phase_table: ((phase, feathering offset rad), …) roll-trim feed-forward (:data:`PHASE_TABLE`).
        t_fb: the feedback starts at t0 + t_fb.
        k_att: attitude error → desired torso rate, 1/s; rate_max caps that rate, rad/s.
        k_rate: bandwidth of the inertial pitch gimbal's rate loop, 1/s.
        k_yaw_rate: bandwidth of the inertial yaw gimbal's rate damping, 1/s;
            yaw_washout: its return-to-centre time constant, s.
        k_roll: rate-feedback gain of the roll-trim servo (dimensionless);
            roll_trim_gain: torso roll per rad of symmetric feathering at trim (rad/rad).
        trim_rate_max: slew limit of the aerodynamic channels, rad/s.
        k_tilt: antisymmetric feathering per rad of pitch-gimbal offset (rad/rad),
            the gimbal's aerodynamic desaturation; k_yaw_aero: antisymmetric
            feathering per rad/s of yaw rate, s.
        gimbal_max: travel of each inertial gimbal, rad.
    """

    roll_sign: float = -1.0
    sweep: float = np.pi / 2
    t_stop: float = 0.06
    flip_sym: tuple = (0.0, 0.2827, 0.6, -1.9338)
    flip_anti: tuple = (0.0, 0.0, 0.0, 0.0)
    t_hold: float = 0.3
    t_blend: float = 0.3
    hold_sym: tuple = (0.0, 0.2827, 0.8, -1.9338)
    hold_anti: tuple = (0.0, 0.0, 0.0, 0.0)
    phase_table: tuple = PHASE_TABLE
    t_fb: float = 0.1
    k_att: float = 6.0
    rate_max: float = 0.9
    k_rate: float = 60.0
    k_yaw_rate: float = 60.0
    yaw_washout: float = 0.3
    k_roll: float = 1.5
    roll_trim_gain: float = 0.75
    trim_rate_max: float = 1.5
    k_tilt: float = 0.3
    k_yaw_aero: float = 0.05
    gimbal_max: float = 1.2

    def __post_init__(self) -> None:
        if self.roll_sign not in (-1, 1, -1.0, 1.0):
            raise ValueError(f"roll_sign must be -1 or +1, got {self.roll_sign!r}")
        for name in ("sweep", "t_stop", "t_blend", "yaw_washout", "roll_trim_gain", "trim_rate_max",
                     "gimbal_max", "rate_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"AttitudeParams.{name} must be a positive finite number, got {v!r}")
        for name in ("t_hold", "t_fb", "k_att", "k_rate", "k_yaw_rate", "k_roll", "k_tilt", "k_yaw_aero"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"AttitudeParams.{name} must be a finite non-negative number, got {v!r}")
        for name in ("flip_sym", "flip_anti", "hold_sym", "hold_anti"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (4,) or not np.all(np.isfinite(v)):
                raise ValueError(f"AttitudeParams.{name} must be 4 finite angles [p, m, e, f] in rad, "
                                 f"got {getattr(self, name)!r}")
        tab = np.asarray(self.phase_table, dtype=float)
        if tab.ndim != 2 or tab.shape[1] != 2 or tab.shape[0] < 2 or not np.all(np.isfinite(tab)):
            raise ValueError("AttitudeParams.phase_table must be at least two finite (phase, offset) pairs")
        if np.any(tab[:, 0] < 0) or np.any(tab[:, 0] >= 1) or np.any(np.diff(tab[:, 0]) <= 0):
            raise ValueError("AttitudeParams.phase_table phases must increase strictly within [0, 1)")


# joint combinations (paper order) through which the feedback acts
_CH_ROLL_TRIM = sym([0.0, 0.0, 0.0, 1.0])      # symmetric feathering: aerodynamic roll trim
_CH_PITCH_GIMBAL = anti([1.0, 0.0, 0.0, 0.0])  # antisymmetric plunge: inertial pitch gimbal
_CH_YAW_GIMBAL = anti([0.0, 1.0, 0.0, 0.0])    # antisymmetric mediolateral: inertial yaw gimbal
_CH_AERO_AUX = anti([0.0, 0.0, 0.0, 1.0])      # antisymmetric feathering: tilt desaturation, yaw damping
_CHANNELS = np.stack([_CH_ROLL_TRIM, _CH_PITCH_GIMBAL, _CH_YAW_GIMBAL, _CH_AERO_AUX])


class PerchingAttitudeController:
    """Stop flapping at t0, flip, then hold the torso inverted by attitude feedback.

    The design is in docs/CONTROL.md.  In short: at t0 the flapping amplitude
    ramps to zero over ``t_stop`` while the wings sweep (one forward, one back)
    into a parachute pose whose trim in the airflow is the torso's inverted
    attitude; the aerodynamic weathervane moment rolls the robot over in
    ~0.1 s, aimed by a wingbeat-phase feed-forward (:data:`PHASE_TABLE`).  From
    t0 + ``t_fb`` a 1 kHz attitude loop acts on the torso through four joint
    combinations: symmetric feathering (aerodynamic roll trim, a rate servo),
    antisymmetric plunge and mediolateral (inertial gimbals that turn the 5 g
    torso against the 11 g of wings: pitch, and yaw damping), and antisymmetric
    feathering (aerodynamic desaturation of the pitch gimbal and yaw damping).
    Only joint targets are commanded; they are tracked by the model's servos
    (gains from :func:`aerobat_mj.constraint.pd_gains`, velocity and
    acceleration feed-forward).

    Args:
        reference: the gait flown before t0, ``reference(t) -> (θ, θ̇, θ̈)``, with a
            :class:`~aerobat_mj.gait.FlappingGait` underneath (the gait protocol's ``flapping``:
            a FlappingGait, PerchingGait or PhaseShiftedGait), whose mean pose and frequency it uses.
        t0: start of the manoeuvre, s.
        params: :class:`AttitudeParams`.
        model: the model the controller is designed on (servo gains, gimbal
            gains); default the bundled one.
        noise_attitude: σ of the attitude measurement error, rad per axis
            (a random rotation at every update).
        noise_rate: σ of the body-rate measurement error, rad/s per axis.
        seed: seed of the measurement noise.
        update_every: simulation steps per feedback update (5: 1 kHz at 0.2 ms).

    Attributes:
        kp, kd: (8,) servo gains, N·m/rad and N·m·s/rad; ki = 0.
        phase0: the wingbeat phase at t0 (fraction); trim0: its feed-forward, rad.
        u: (4,) feedback offsets [roll trim, pitch gimbal, yaw gimbal, aux], rad.
    """

    ki = 0.0

    def __init__(self, reference, t0: float = PAPER_T0, params: AttitudeParams | None = None, *,
                 model: mujoco.MjModel | None = None, noise_attitude: float = 0.0, noise_rate: float = 0.0,
                 seed: int = 0, update_every: int = 5) -> None:
        if not callable(reference):
            raise ValueError("reference must be a gait: reference(t) -> (θ, θ̇, θ̈)")
        if not (isinstance(t0, (int, float)) and np.isfinite(t0) and t0 >= 0):
            raise ValueError(f"t0 must be a finite non-negative number of seconds, got {t0!r}")
        if params is not None and not isinstance(params, AttitudeParams):
            raise ValueError(f"params must be an AttitudeParams, got {type(params).__name__}")
        for name, v in (("noise_attitude", noise_attitude), ("noise_rate", noise_rate)):
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite non-negative number, got {v!r}")
        if not (isinstance(update_every, (int, np.integer)) and update_every >= 1):
            raise ValueError(f"update_every must be a positive integer number of steps, got {update_every!r}")
        self.reference = reference
        self.t0 = float(t0)
        self.params = p = params or AttitudeParams()
        m = model if model is not None else load_model()
        self.kp, self.kd, self.inertia = pd_gains(m)
        self.noise_attitude, self.noise_rate, self.seed = float(noise_attitude), float(noise_rate), seed
        self.update_every = int(update_every)
        self._mean = sym(_flapping(reference).mean)
        sweep = anti([0.0, -p.roll_sign * p.sweep, 0.0, 0.0])
        self._flip = sym(p.flip_sym) + anti(p.flip_anti) + sweep
        self._hold = sym(p.hold_sym) + anti(p.hold_anti) + sweep
        C = _connection(m, self._mean + self._hold)
        self.gain_pitch = float(C[1] @ _CH_PITCH_GIMBAL)
        self.gain_yaw = float(C[2] @ _CH_YAW_GIMBAL)
        self.phase0 = _gait_phase(reference, self.t0)
        tab = np.asarray(p.phase_table, dtype=float)
        self.trim0 = float(np.interp(self.phase0, tab[:, 0], tab[:, 1], period=1.0))
        self.reset()

    # -- state ---------------------------------------------------------------
    def reset(self) -> None:
        """Forget the run: measurements, feedback state, timing, noise generator."""
        self.rng = np.random.default_rng(self.seed)
        self.z_target = None
        self.u = np.zeros(4)
        self.ud = np.zeros(4)
        self.udd = np.zeros(4)
        self._k = 0
        self._started = False
        self._t_last = None
        self._t_update = self._t_command = 0.0
        self._n_update = self._n_command = 0

    def _measure(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The torso attitude R_B (3, 3) and body rate ω_B (3,) rad/s as the sensors report them."""
        R = quat_to_mat(qpos[3:7])
        w = np.array(qvel[3:6], dtype=float)
        if self.noise_attitude > 0:
            R = R @ rotvec_to_mat(self.rng.normal(0.0, self.noise_attitude, 3))
        if self.noise_rate > 0:
            w = w + self.rng.normal(0.0, self.noise_rate, 3)
        return R, w

    def observe(self, t: float, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Take the state at time t (s): qpos (15,), qvel (14,) (called before every :meth:`command`)."""
        if t < self.t0:
            return
        if self.z_target is None:
            R, _ = self._measure(qpos, qvel)
            self.z_target = -R[:, 2]          # inverted relative to the attitude at t0
            self._started = True
            self.u[0] = self.trim0
        if t < self.t0 + self.params.t_fb:
            return
        self._k += 1
        if (self._k - 1) % self.update_every:
            return
        tic = time.perf_counter()
        h = (t - self._t_last) if self._t_last is not None else self.update_every * 2e-4
        self._t_last = t
        R, w = self._measure(qpos, qvel)
        self._feedback(R, w, max(h, 1e-9))
        self._t_update += time.perf_counter() - tic
        self._n_update += 1

    def _feedback(self, R: np.ndarray, w: np.ndarray, h: float) -> None:
        """One update of the attitude law from the measured R_B and ω_B (rad/s); h = update period, s."""
        p = self.params
        b = R.T @ self.z_target                      # the inverted direction in body axes
        ang = float(np.arccos(np.clip(b[2], -1.0, 1.0)))
        s = float(np.hypot(b[0], b[1]))
        e = np.array([-b[1], b[0]]) * (ang / s if s > 1e-9 else 0.0)   # rotation needed, body x and y, rad
        w_des = p.k_att * e
        nrm = float(np.sqrt(w_des @ w_des))
        if nrm > p.rate_max:
            w_des *= p.rate_max / nrm
        lim = p.trim_rate_max
        # roll about the wing line: aerodynamic trim through symmetric feathering, a rate servo
        self.ud[0] = float(np.clip((w_des[0] + p.k_roll * (w_des[0] - w[0])) / p.roll_trim_gain, -lim, lim))
        # pitch: inertial gimbal, d/dt(g·u̇) = K·(ω_des − ω)
        self.udd[1] = p.k_rate * (w_des[1] - w[1]) / self.gain_pitch
        # yaw (free heading): inertial damping with a wash-out back to centre
        tw = p.yaw_washout
        self.udd[2] = p.k_yaw_rate * (-w[2]) / self.gain_yaw - 2.0 * self.ud[2] / tw - self.u[2] / tw ** 2
        # antisymmetric feathering: desaturates the pitch gimbal and damps yaw aerodynamically
        want = p.k_tilt * self.u[1] - p.k_yaw_aero * w[2]
        self.ud[3] = float(np.clip((want - self.u[3]) / h, -lim, lim))

    def advance(self, t: float, theta: np.ndarray, dt: float) -> None:
        """Integrate the feedback offsets over a step of dt (s) starting at t."""
        if not self._started or t < self.t0 + self.params.t_fb:
            return
        gm = self.params.gimbal_max
        self.ud[1:3] += self.udd[1:3] * dt
        self.u += self.ud * dt
        for k in (1, 2):
            if abs(self.u[k]) > gm:
                self.u[k] = float(np.clip(self.u[k], -gm, gm))
                self.ud[k] = self.udd[k] = 0.0

    # -- joint targets ------------------------------------------------------
    def target(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(θ, θ̇, θ̈) joint targets at t (s): rad, rad/s, rad/s² (paper order)."""
        th, thd, thdd = self.reference(t)
        if t < self.t0:
            return th, thd, thdd
        p = self.params
        osc, oscd, oscdd = th - self._mean, thd, thdd
        s, sd, sdd = smoothstep((t - self.t0) / p.t_stop)
        sd, sdd = sd / p.t_stop, sdd / p.t_stop ** 2
        s2, s2d, s2dd = smoothstep((t - self.t0 - p.t_hold) / p.t_blend)
        s2d, s2dd = s2d / p.t_blend, s2dd / p.t_blend ** 2
        dh = self._hold - self._flip
        fb, fbd, fbdd = self.u @ _CHANNELS, self.ud @ _CHANNELS, self.udd @ _CHANNELS
        return (self._mean + s * self._flip + s2 * dh + (1.0 - s) * osc + fb,
                sd * self._flip + s2d * dh - sd * osc + (1.0 - s) * oscd + fbd,
                sdd * self._flip + s2dd * dh - sdd * osc - 2.0 * sd * oscd + (1.0 - s) * oscdd + fbdd)

    def command(self, t: float, theta: np.ndarray) -> np.ndarray:
        """Servo command (8,), rad: the target with velocity and acceleration feed-forward."""
        tic = time.perf_counter()
        th, thd, thdd = self.target(t)
        out = pd_command(th, thd, thdd, self.kp, self.kd, self.inertia)
        self._t_command += time.perf_counter() - tic
        self._n_command += 1
        return out

    def timing(self) -> dict:
        """Mean wall time of one feedback update (measurement + law) and of one servo command, µs."""
        return {"update_us": 1e6 * self._t_update / max(self._n_update, 1), "updates": self._n_update,
                "command_us": 1e6 * self._t_command / max(self._n_command, 1), "commands": self._n_command}


def _flapping(reference) -> FlappingGait:
    """The :class:`~aerobat_mj.gait.FlappingGait` under the reference (the gait protocol's ``flapping``)."""
    flap = flapping_of(reference)
    if flap is None:
        raise ValueError("the reference gait must have a flapping gait underneath (a FlappingGait, PerchingGait "
                         "or PhaseShiftedGait of one): its mean pose and frequency set the controller")
    return flap


def _gait_phase(reference, t: float) -> float:
    """Wingbeat phase of the reference at t as a fraction of a beat in [0, 1): plunge = A·cos(2π·phase)."""
    flap = _flapping(reference)
    th, thd, _ = reference(float(t))
    w = 2.0 * np.pi * flap.frequency_hz
    x = float(th[0] - flap.mean[0])
    v = float(thd[0])
    return float((np.arctan2(-v / w, x) / (2.0 * np.pi)) % 1.0)


def _connection(model: mujoco.MjModel, theta: np.ndarray) -> np.ndarray:
    """The torso's body-frame angular velocity per hinge rate at zero momentum, (3, 8), rad/rad.

    From the momentum map (the "mechanical connection"): the free-joint twist
    that keeps Π and the CoM velocity unchanged when the hinges move at θ̇,
    evaluated at pose θ (rad, paper order).  Column j is the torso rotation per
    radian of hinge j when the heavy wings are free to react.
    """
    ix = AerobatIndex(model)
    d = mujoco.MjData(model)
    d.qpos[:] = model.qpos0
    d.qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
    ix.set_joints(d.qpos, theta)
    mujoco.mj_fwdPosition(model, d)
    return momentum_connection(model, d, ix)[3:6]
