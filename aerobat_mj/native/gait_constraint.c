// aerobat.gait_constraint: the paper's joint-acceleration (nonholonomic) constraint, as a MuJoCo
// engine plugin with the actuator capability.
//
// The native mirror of aerobat_mj/constraint.py (ExactConstraint, ClosedLoopTarget) and
// aerobat_mj/gait.py (FlappingGait, PerchingOffset, PhaseShiftedGait): tests/test_gait_plugin.py
// holds the two to round-off.  Units: SI (s, rad, rad/s, rad/s^2, N*m); the config takes angles in
// degrees, as the paper's k1 and k2 do.
//
// What it does.  The instance drives eight hinge actuators, declared in the paper's joint order
// [plunge, mediolateral, elbow, feathering], left wing then right.  At every call (every integrator
// stage) it evaluates the commanded joint acceleration theta_ddot_c(t) and writes the exact Lagrange
// multiplier (eq. lagrangian_multiplier, with the corrected sign of docs/REPRODUCTION.md section 1 row 1)
//     lambda = (J M^-1 J^T)^-1 (theta_ddot_c - J M^-1 (tau - h))
// as the actuators' forces, so that the hinges follow theta_ddot_c exactly.  tau is every other
// generalized force: qfrc_passive (springs, dampers and passive plugins such as aerobat.strip_aero),
// qfrc_applied and xfrc_applied; h is qfrc_bias.  Both are current when MuJoCo calls actuator plugins
// (in mj_fwdActuation, after the velocity stage and mj_passive, before qfrc_actuator is assembled).
// The only array it writes is actuator_force at its own actuators' entries (an actuator plugin's
// output: MuJoCo has put gain * ctrl there, which it replaces, so these actuators ignore ctrl).  The
// instance's actuators must be the only actuators on the robot, and the robot must have no contacts,
// joint limits or equality constraints: their forces are computed after actuation, so a lambda
// computed here could not account for them.  Such a model is refused at load time with a message
// saying which.
//
// The commanded acceleration.  theta_r(t) is the flapping gait of eq. desired_trajectory, shifted in
// time by `shift` (aerobat_mj.gait.PhaseShiftedGait),
//     theta_j(t) = mean_j + A_j cos(2 pi f (t + shift) + phi_j)   (phi_p = 0; right wing = left wing),
// plus, when perching is on, the triangular offset of eq. offset_trajectory at the unshifted t (+d on
// the left, and -d ("paper" symmetry) or +d ("mirror") on the right, rising over [t0, t0+T), falling
// over [t0+T, t0+2T)).  The target is either open loop, theta_ddot_c = theta_ddot_r, or the closed
// loop of eq. optimization_2_constraints, theta_ddot_c = [theta_ddot_r] - kp (theta - theta_r)
// - kd (theta_dot - theta_dot_r), the bracket present with feedforward on.
//
// Per-simulation gaits.  All gait parameters live in the instance's plugin_state, laid out by the
// table of aerobat_mj/native/layout.py (the generated header gait_state.h), and set on every reset
// from the config that init read: one mujoco.batch.Batch or mujoco.rollout call can hold a whole
// population of gaits, each member's state row carrying its own (aerobat_mj.constraint.gait_state
// writes it).
//
// The servo law (law="servo").  The same instance can instead drive the hinges as the package's PD
// mode does: eight position servos whose command is the gait with velocity and acceleration
// feed-forward (servo_compute below; the gains are per-simulation state too, so perturbed members
// carry their own).  Its command can be shaped per simulation and per control step (the state's
// COMMAND fields, off on reset): a fade-out of the flapping and a ramped joint offset with its rate
// as feed-forward (the Gymnasium env's control law).
// It is an ordinary actuator: none of the exact law's structure checks apply.
// It needs one integrator stage per step with the joint damping implicit (implicitfast, implicit,
// or Euler with its implicit joint damping, which gives implicitfast's numbers bit for bit here);
// init refuses RK4 (4 stages, damping explicit: the 320-Hz servos diverge within 3 steps at 0.1 ms)
// and Euler with mjDSBL_EULERDAMP (diverges within 6 steps).
//
// Threads and copies.  The plugin keeps no global state.  Its configuration, read and checked once
// in init, and its work space live in plugin_data: one copy per mjData (mujoco.rollout and
// mujoco.batch give each thread or member its own mjData), copied by memcpy when MuJoCo copies an
// mjData.

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#include "config.h"
#include "gait_state.h"  // generated from aerobat_mj/native/layout.py: S_* offsets, NSTATE

static const char kName[] = "aerobat.gait_constraint";

// the layout this library was built with (tests compare it with layout.py's table)
__attribute__((visibility("default"))) const char aerobat_gait_state_layout[] = AEROBAT_GAIT_STATE_LAYOUT;

// ---------------------------------------------------------------------------------------------
// Configuration attributes: the reset value of the state and the law; each read and checked once,
// in init.

static const char* const kAttributes[] = {
  "k1",           // [mean_p mean_m mean_e mean_f A_p A_m A_e A_f phi_m phi_e phi_f], degrees;
                  //   default: the paper's optimum, eq. optimized_parameters
  "frequency",    // flapping frequency f, Hz, > 0; default 10 (Table I)
  "perching",     // "off" (default) or "on": add the perching offset
  "t0",           // start of the perching offset, s; default 1.0724 (eq. optimized_parameters_2)
  "T",            // ramp time of the offset, s, > 0; default 0.2
  "d",            // offset amplitudes [d_p d_m d_e d_f], degrees; default -55.7 0 0 -16.6
  "symmetry",     // "paper" (default: -d on the right wing) or "mirror" (+d on the right)
  "target",       // "open" (default: theta_ddot_c = theta_ddot_r) or "closed" (closed loop)
  "kp",           // closed-loop position gain, 1/s^2, >= 0; default 120
  "kd",           // closed-loop rate gain, 1/s, >= 0; default 120
  "feedforward",  // "true" (default) or "false": add theta_ddot_r in the closed loop
  "shift",        // time shift of the flapping base, s, finite; default 0: theta_base(t + shift)
  "law",          // "exact" (default: the Lagrange multiplier) or "servo" (position servos, below)
  "servo_kp",     // servo law: eight position gains, N*m/rad, > 0 (paper order); required with it
  "servo_inertia",  // servo law: eight acceleration feed-forward inertias, kg*m^2, >= 0; default 0
};
#define NATTRIBUTE ((int)(sizeof(kAttributes) / sizeof(kAttributes[0])))
#define NJOINT 8

static const double kPaperK1[11] = {-75.3, -16.2, -50.7, -9.2, 45.0, 17.3, 27.2, 29.1,
                                    -91.0, -112.0, -92.5};
static const double kPaperD[4] = {-55.7, 0.0, 0.0, -16.6};

enum { LAW_EXACT = 0, LAW_SERVO = 1 };

// One instance's configuration, model indices and work space: one block of nbytes (the struct, then
// the work space and the index array its pointers address).
typedef struct {
  size_t nbytes;         // size of the whole block
  mjtNum state0[NSTATE];  // the reset value of plugin_state, from the config
  int law;               // LAW_EXACT or LAW_SERVO
  int actuator[NJOINT];  // actuator ids, paper order
  int out[NJOINT];       // their actuator_force addresses
  int dof[NJOINT];       // hinge dof addresses
  int qadr[NJOINT];      // hinge qpos addresses
  mjtNum gear[NJOINT];   // transmission gears (force = lambda / gear)
  int nother;            // dofs that are not the eight hinges (nv - 8)
  mjtNum* scratch;       // (2 nv^2 + 3 nv,) work space of compute: this mjData's own
  int* other;            // (nv,) the addresses of the other dofs (nother used)
} GaitConfig;
_Static_assert(offsetof(GaitConfig, nbytes) == 0, "config.h's block helpers read the size first");

static size_t scratch_size(int nv) { return (size_t)(2 * nv * nv + 3 * nv); }

static void rebase(GaitConfig* cfg, int nv) {
  char* p = (char*)cfg + sizeof(GaitConfig);
  cfg->scratch = (mjtNum*)p;
  cfg->other = (int*)(p + sizeof(mjtNum) * scratch_size(nv));
}

// ---------------------------------------------------------------------------------------------
// Config reading.

// the state's reset value from the config, and the law (LAW_EXACT or LAW_SERVO); 0 on success
static int config_state(const mjModel* m, int instance, mjtNum* s, int* law_out) {
  static const double kZero[NJOINT] = {0};
  const mjtNum deg = mjPI / 180.0;
  int perch, mirror, closed, noff, law;
  if (config_read_numbers(m, instance, kName, "k1", 11, kPaperK1, CONFIG_FINITE,
                          "eleven numbers (degrees)", s + S_K1) ||
      config_read_number(m, instance, kName, "frequency", 10.0, CONFIG_POSITIVE, s + S_FREQ) ||
      config_read_choice(m, instance, kName, "perching", "off", "on", &perch) ||
      config_read_number(m, instance, kName, "t0", 1.0724, CONFIG_FINITE, s + S_T0) ||
      config_read_number(m, instance, kName, "T", 0.2, CONFIG_POSITIVE, s + S_T) ||
      config_read_numbers(m, instance, kName, "d", 4, kPaperD, CONFIG_FINITE, "four numbers (degrees)",
                          s + S_D) ||
      config_read_choice(m, instance, kName, "symmetry", "paper", "mirror", &mirror) ||
      config_read_choice(m, instance, kName, "target", "open", "closed", &closed) ||
      config_read_number(m, instance, kName, "kp", 120.0, CONFIG_NONNEGATIVE, s + S_KP) ||
      config_read_number(m, instance, kName, "kd", 120.0, CONFIG_NONNEGATIVE, s + S_KD) ||
      config_read_choice(m, instance, kName, "feedforward", "true", "false", &noff) ||
      config_read_number(m, instance, kName, "shift", 0.0, CONFIG_FINITE, s + S_SHIFT) ||
      config_read_choice(m, instance, kName, "law", "exact", "servo", &law)) {
    return -1;
  }
  if (law == LAW_SERVO && !config_value(m, instance, "servo_kp")) {
    return config_fail(kName, instance, "servo_kp", "(unset)",
                       "eight position gains > 0, N*m/rad, with law=\"servo\"");
  }
  if (config_read_numbers(m, instance, kName, "servo_kp", NJOINT, kZero,
                          law == LAW_SERVO ? CONFIG_POSITIVE : CONFIG_NONNEGATIVE,
                          "eight numbers > 0 (N*m/rad)", s + S_SKP) ||
      config_read_numbers(m, instance, kName, "servo_inertia", NJOINT, kZero, CONFIG_NONNEGATIVE,
                          "eight numbers >= 0 (kg*m^2)", s + S_SI)) {
    return -1;
  }
  for (int i = 0; i < 11; i++) s[S_K1 + i] *= deg;
  for (int i = 0; i < 4; i++) s[S_D + i] *= deg;
  s[S_PERCH] = perch;
  s[S_RIGHT] = mirror ? 1.0 : -1.0;
  s[S_CLOSED] = closed;
  s[S_FF] = noff ? 0.0 : 1.0;
  *law_out = law;
  return 0;
}

// ---------------------------------------------------------------------------------------------
// Structure checks: what the exact lambda (or the servo law) needs of the model.

static int refuse(int instance, const char* why) {
  mju_warning("%s (instance %d): %s", kName, instance, why);
  return -1;
}

// the instance's eight actuators (paper order) into cfg; 0 on success
static int find_actuators(const mjModel* m, int instance, GaitConfig* cfg) {
  int n = 0;
  for (int a = 0; a < m->nactuator; a++) {
    if (m->actuator_plugin[a] != instance) continue;
    if (n == NJOINT) {
      return refuse(instance, "drives more than 8 actuators; it needs exactly the 8 hinges in paper order");
    }
    int j = m->actuator_trnid[2 * a];
    if (m->actuator_trntype[a] != mjTRN_JOINT || j < 0 || m->jnt_type[j] != mjJNT_HINGE ||
        m->actuator_outnum[a] != 1) {
      return refuse(instance, "each of its actuators must act on one hinge joint (joint transmission)");
    }
    cfg->actuator[n] = a;
    cfg->out[n] = m->actuator_outadr[a];
    cfg->dof[n] = m->jnt_dofadr[j];
    cfg->qadr[n] = m->jnt_qposadr[j];
    cfg->gear[n] = m->actuator_gear[6 * m->actuator_outadr[a]];
    if (cfg->gear[n] == 0) return refuse(instance, "an actuator has gear 0");
    n++;
  }
  if (n != NJOINT) {
    return refuse(instance, "needs exactly 8 actuators (the hinges in paper order: plunge, mediolateral, "
                            "elbow, feathering, left then right)");
  }
  cfg->nother = 0;
  for (int v = 0; v < m->nv; v++) {
    int hinge = 0;
    for (int k = 0; k < NJOINT; k++) hinge |= cfg->dof[k] == v;
    if (!hinge) cfg->other[cfg->nother++] = v;
  }
  if (cfg->nother != m->nv - NJOINT) return refuse(instance, "two of its actuators drive the same hinge");
  return 0;
}

// the exact law: nothing but the instance may act on the robot after actuation; 0 if so
static int check_exact_structure(const mjModel* m, int instance, const GaitConfig* cfg) {
  // the robot: the tree holding the hinges
  int root = m->body_rootid[m->jnt_bodyid[m->actuator_trnid[2 * cfg->actuator[0]]]];
  if (m->neq > 0) {
    return refuse(instance, "the model has equality constraints, whose forces the exact lambda cannot "
                            "include; remove them, or use the PD servos (constraint='pd')");
  }
  for (int j = 0; j < m->njnt; j++) {
    if (m->jnt_limited[j] && m->body_rootid[m->jnt_bodyid[j]] == root) {
      return refuse(instance, "a joint of the robot is limited; joint-limit forces would break the exact "
                              "lambda: make the robot's joints unlimited (limited=\"false\")");
    }
  }
  for (int g = 0; g < m->ngeom; g++) {
    if (m->body_rootid[m->geom_bodyid[g]] == root && (m->geom_contype[g] || m->geom_conaffinity[g])) {
      return refuse(instance, "a geom of the robot can collide; contact forces would break the exact "
                              "lambda: set contype=\"0\" conaffinity=\"0\" on the robot's geoms");
    }
  }
  for (int p = 0; p < m->npair; p++) {
    int b1 = m->geom_bodyid[m->pair_geom1[p]], b2 = m->geom_bodyid[m->pair_geom2[p]];
    if (m->body_rootid[b1] == root || m->body_rootid[b2] == root) {
      return refuse(instance, "a contact pair involves the robot; contact forces would break the exact lambda");
    }
  }
  for (int a = 0; a < m->nactuator; a++) {
    if (m->actuator_plugin[a] == instance || m->actuator_trntype[a] != mjTRN_JOINT) continue;
    int j = m->actuator_trnid[2 * a];
    if (j >= 0 && m->body_rootid[m->jnt_bodyid[j]] == root) {
      return refuse(instance, "another actuator acts on the robot; the exact constraint must be the only "
                              "one (remove the servos, as models/aerobat_flight.xml does)");
    }
  }
  return 0;
}

// the servo law: one integrator stage per step with the joint damping implicit; 0 if so
static int check_servo_integrator(const mjModel* m, int instance) {
  int integrator = m->opt.integrator;
  int euler_damping = integrator == mjINT_EULER && !(m->opt.disableflags & mjDSBL_EULERDAMP);
  if (integrator == mjINT_IMPLICITFAST || integrator == mjINT_IMPLICIT || euler_damping) return 0;
  mju_warning("%s (instance %d): the servo law (law=\"servo\") found integrator %s%s; it needs "
              "implicitfast or implicit (one stage per step, the servos' damping implicit as joint "
              "damping; Euler with its joint damping on is the same)", kName, instance,
              config_integrator_name(integrator),
              integrator == mjINT_EULER ? " with its implicit joint damping disabled (eulerdamp)" : "");
  return -1;
}

static GaitConfig* make_config(const mjModel* m, int instance) {
  const int nv = m->nv;
  const size_t nbytes = sizeof(GaitConfig) + sizeof(mjtNum) * scratch_size(nv) + sizeof(int) * (nv + 1);
  GaitConfig* cfg = calloc(1, nbytes);
  if (!cfg) {
    refuse(instance, "out of memory");
    return NULL;
  }
  cfg->nbytes = nbytes;
  rebase(cfg, nv);
  if (config_state(m, instance, cfg->state0, &cfg->law) || find_actuators(m, instance, cfg) ||
      (cfg->law == LAW_EXACT && check_exact_structure(m, instance, cfg)) ||
      (cfg->law == LAW_SERVO && check_servo_integrator(m, instance))) {
    free(cfg);
    return NULL;
  }
  return cfg;
}

// ---------------------------------------------------------------------------------------------
// theta_ddot_c (mirrors gait.FlappingGait, gait.PhaseShiftedGait, gait.PerchingOffset and
// constraint.ClosedLoopTarget).

// the flapping base of eq. desired_trajectory at the shifted time t + shift
static void flapping(const mjtNum* s, mjtNum t, mjtNum th[NJOINT], mjtNum thd[NJOINT],
                     mjtNum thdd[NJOINT]) {
  const mjtNum w = 2.0 * mjPI * s[S_FREQ];
  const mjtNum tb = t + s[S_SHIFT];  // the flapping base's time (shift 0: exactly t)
  for (int k = 0; k < NJOINT; k++) {
    int j = k % 4;
    mjtNum phase = j == 0 ? 0.0 : s[S_K1 + 8 + j - 1];
    mjtNum amp = s[S_K1 + 4 + j];
    mjtNum arg = w * tb + phase;
    mjtNum c = cos(arg), sn = sin(arg);
    th[k] = amp * c + s[S_K1 + j];
    thd[k] = -(amp * w) * sn;
    thdd[k] = -(amp * w * w) * c;
  }
}

// the perching offset of eq. offset_trajectory at the unshifted t, added when perching is on
static void perching_offset(const mjtNum* s, mjtNum t, mjtNum th[NJOINT], mjtNum thd[NJOINT]) {
  if (s[S_PERCH] == 0) return;
  mjtNum u = (t - s[S_T0]) / s[S_T];
  mjtNum shape = u < 1.0 ? u : 2.0 - u;
  shape = shape < 0 ? 0 : (shape > 1 ? 1 : shape);
  mjtNum rate = ((u >= 0 && u < 1) ? 1.0 : ((u >= 1 && u < 2) ? -1.0 : 0.0)) / s[S_T];
  for (int k = 0; k < NJOINT; k++) {
    mjtNum dd = s[S_D + k % 4] * (k < 4 ? 1.0 : s[S_RIGHT]);
    th[k] += shape * dd;
    thd[k] += rate * dd;
  }
}

static void reference(const mjtNum* s, mjtNum t, mjtNum th[NJOINT], mjtNum thd[NJOINT],
                      mjtNum thdd[NJOINT]) {
  flapping(s, t, th, thd, thdd);
  perching_offset(s, t, th, thd);
}

static void commanded(const mjData* d, const GaitConfig* cfg, const mjtNum* s, mjtNum thdd_c[NJOINT]) {
  mjtNum th[NJOINT], thd[NJOINT], thdd[NJOINT];
  reference(s, d->time, th, thd, thdd);
  if (s[S_CLOSED] == 0) {
    mju_copy(thdd_c, thdd, NJOINT);
    return;
  }
  for (int k = 0; k < NJOINT; k++) {
    mjtNum out = -s[S_KP] * (d->qpos[cfg->qadr[k]] - th[k]) - s[S_KD] * (d->qvel[cfg->dof[k]] - thd[k]);
    thdd_c[k] = s[S_FF] != 0 ? out + thdd[k] : out;
  }
}

// ---------------------------------------------------------------------------------------------
// The two laws.

// The servo law's fade-out (fade_T > 0): the flapping base's oscillation about its mean theta_bar
// (the k1 means) faded to zero with the C2 smoothstep s of u = (t - fade_t0)/fade_T (gait.smoothstep:
// s = 10u^3 - 15u^4 + 6u^5 on [0, 1], 0 below, 1 above), differentiated exactly:
//     theta = theta_bar + (1 - s) osc,  theta_dot = (1 - s) theta_dot - s' osc,
//     theta_ddot = (1 - s) theta_ddot - 2 s' theta_dot - s'' osc,   osc = theta - theta_bar,
// s' and s'' the derivatives in t.  The operations and their order are those of the env's numpy
// reference (aerobat_mj/envs/engine.py, _BaseCommand), so the two round alike.
static void fade_out(const mjtNum* s, mjtNum t, mjtNum th[NJOINT], mjtNum thd[NJOINT],
                     mjtNum thdd[NJOINT]) {
  const mjtNum T = s[S_FADE_T];
  const mjtNum u = (t - s[S_FADE_T0]) / T;
  const int inside = u > 0.0 && u < 1.0;
  const mjtNum v = u < 0.0 ? 0.0 : (u > 1.0 ? 1.0 : u);
  const mjtNum v2 = v * v;
  const mjtNum one_v = 1.0 - v;
  const mjtNum sm = v2 * v * (10.0 - 15.0 * v + 6.0 * v2);
  const mjtNum sd = (inside ? 30.0 * v2 * (one_v * one_v) : 0.0) / T;
  const mjtNum sdd = (inside ? 60.0 * v * one_v * (1.0 - 2.0 * v) : 0.0) / (T * T);
  const mjtNum one_s = 1.0 - sm;
  for (int k = 0; k < NJOINT; k++) {
    mjtNum mean = s[S_K1 + k % 4];
    mjtNum osc = th[k] - mean;
    mjtNum a = one_s * thdd[k] - (2.0 * sd) * thd[k];
    thdd[k] = a - sdd * osc;
    thd[k] = one_s * thd[k] - sd * osc;
    th[k] = mean + one_s * osc;
  }
}

// The servo law: each hinge's actuator is a position servo on the gait,
//     force = kp (u - theta),  u = theta_r + (kv/kp) theta_dot_r + (I/kp) theta_ddot_r,
// the command of aerobat_mj.constraint.pd_command, with the gait taken at t + h/2 (h the timestep):
// with one stage per step (Euler, implicit, implicitfast) that is the zero-order hold of the command
// at the step's midpoint that the package's Python PD loop sets as ctrl.  The servo's damping
// -kv theta_dot is the hinge's joint damping (dof_damping, read here as kv), so that the implicit
// integrators treat it implicitly, as they would a position actuator's kv.
//
// Command shaping (the COMMAND fields of the state, all 0 on reset: off).  With fade_T > 0 the
// flapping base fades out (fade_out above; before the perching offset, which is not faded).  With
// ramp_T > 0 a joint offset ramps linearly from offset_prev to offset_next over [ramp_t, ramp_t +
// ramp_T] (a first-order hold of a control signal; before the ramp offset_prev, after it
// offset_next), and the ramp's rate is velocity feed-forward:
//     u += (prev + (next - prev) a) + ((kv/kp) (next - prev)) / ramp_T,   a = (t + h/2 - ramp_t)/ramp_T,
// the rate term only while 0 < a < 1 (aerobat_mj.envs.engine.ramp_command, in its order of operations).
static void servo_compute(const mjModel* m, mjData* d, const GaitConfig* cfg, const mjtNum* s) {
  mjtNum th[NJOINT], thd[NJOINT], thdd[NJOINT];
  const mjtNum t = d->time + 0.5 * m->opt.timestep;
  flapping(s, t, th, thd, thdd);
  if (s[S_FADE_T] > 0) fade_out(s, t, th, thd, thdd);
  perching_offset(s, t, th, thd);
  const mjtNum ramp_T = s[S_RAMP_T];
  const mjtNum a = ramp_T > 0 ? (t - s[S_RAMP_T0]) / ramp_T : 0.0;
  for (int k = 0; k < NJOINT; k++) {
    mjtNum kp = s[S_SKP + k], kv = m->dof_damping[cfg->dof[k]];
    mjtNum kv_kp = kv / kp;
    mjtNum u = th[k] + kv_kp * thd[k] + (s[S_SI + k] / kp) * thdd[k];
    if (ramp_T > 0) {
      mjtNum prev = s[S_OPREV + k], next = s[S_ONEXT + k], step = next - prev;
      if (a <= 0.0) {
        u = u + prev;
      } else if (a >= 1.0) {
        u = u + next;
      } else {
        u = (u + (prev + step * a)) + kv_kp * step / ramp_T;
      }
    }
    d->actuator_force[cfg->out[k]] = (kp * u + (-kp) * d->qpos[cfg->qadr[k]]) / cfg->gear[k];
  }
}

// The exact law: lambda from every other force, into the actuators' forces.
static void exact_compute(const mjModel* m, mjData* d, const GaitConfig* cfg, const mjtNum* s) {
  const int nv = m->nv;

  // f = tau - h: passive (air included) + applied + J^T xfrc - bias
  mjtNum* f = cfg->scratch;
  mju_sub(f, d->qfrc_passive, d->qfrc_bias, nv);
  mju_addTo(f, d->qfrc_applied, nv);
  for (int b = 1; b < m->nbody; b++) {
    const mjtNum* x = d->xfrc_applied + 6 * b;
    if (x[0] || x[1] || x[2] || x[3] || x[4] || x[5]) {
      mj_applyFT(m, d, x, x + 3, d->xipos + 3 * b, b, f);
    }
  }
  // The hinges' accelerations are given (a = theta_ddot_c), so lambda follows from the block rows
  // of M qacc = f + J^T lambda over the other dofs o and the hinges h:
  //     M_oo qacc_o = f_o - M_oh a,     lambda = M_ho qacc_o + M_hh a - f_h,
  // which equals (J M^-1 J^T)^-1 (a - J M^-1 f) (the Schur complement of M_oo is (M^-1)_hh^-1) and
  // costs one dense Cholesky solve of the no x no block (no = nv - 8: the free joint's 6 for the robot
  // alone) instead of nine sparse solves with M.
  mjtNum* full = f + nv;              // (nv, nv) dense M
  mjtNum* Moo = full + nv * nv;       // (no, no)
  mjtNum* r = Moo + nv * nv;          // (no,) the right-hand side f_o - M_oh a
  mjtNum* y = r + nv;                 // (no,) qacc_o
  mj_fullM(m, d, full);
  mjtNum a[NJOINT];
  commanded(d, cfg, s, a);
  const int no = cfg->nother;
  const int* o = cfg->other;
  for (int i = 0; i < no; i++) {
    mjtNum ri = f[o[i]];
    const mjtNum* row = full + o[i] * nv;
    for (int k = 0; k < NJOINT; k++) ri -= row[cfg->dof[k]] * a[k];
    r[i] = ri;
    for (int j = 0; j < no; j++) Moo[i * no + j] = row[o[j]];
  }
  if (no > 0) {
    if (mju_cholFactor(Moo, no, 0) < no) {
      mju_warning("%s: the inertia of the unconstrained dofs is singular at t = %g; no constraint force "
                  "applied", kName, d->time);
      for (int k = 0; k < NJOINT; k++) d->actuator_force[cfg->out[k]] = 0;
      return;
    }
    mju_cholSolve(y, Moo, r, no);
  }
  for (int k = 0; k < NJOINT; k++) {
    const mjtNum* row = full + cfg->dof[k] * nv;
    mjtNum lam = -f[cfg->dof[k]];
    for (int i = 0; i < no; i++) lam += row[o[i]] * y[i];
    for (int l = 0; l < NJOINT; l++) lam += row[cfg->dof[l]] * a[l];
    d->actuator_force[cfg->out[k]] = lam / cfg->gear[k];
  }
}

// ---------------------------------------------------------------------------------------------
// Plugin callbacks.

static int gait_nstate(const mjModel* m, int instance) {
  (void)m;
  (void)instance;
  return NSTATE;
}

static int gait_init(const mjModel* m, mjData* d, int instance) {
  return config_store_block(d, instance, make_config(m, instance));
}

static void gait_destroy(mjData* d, int instance) { config_free_block(d, instance); }

// MuJoCo calls copy after mj_copyData has given dest back its own plugin_data (made by its init):
// make its configuration a copy of src's (the work space is not copied: compute overwrites it),
// reusing dest's block when it has the same size.  Allocation failure is an error (mju_error),
// never an instance left without its data.
static void gait_copy(mjData* dest, const mjModel* m, const mjData* src, int instance) {
  const GaitConfig* from = (const GaitConfig*)src->plugin_data[instance];
  GaitConfig* to = (GaitConfig*)config_copy_target(dest, src, instance, kName);
  if (!to) return;
  memcpy(to, from, sizeof(GaitConfig));
  rebase(to, m->nv);
  memcpy(to->other, from->other, sizeof(int) * m->nv);
  dest->plugin_data[instance] = (uintptr_t)to;
}

// the state from the config stored by init (never re-parsed); reset must not fail, so a missing
// plugin_data (which MuJoCo never passes after a successful init) zeroes the state with a warning
static void gait_reset(const mjModel* m, mjtNum* plugin_state, void* plugin_data, int instance) {
  (void)m;
  const GaitConfig* cfg = (const GaitConfig*)plugin_data;
  if (!cfg) {
    mju_warning("%s (instance %d): reset without plugin data; state set to 0", kName, instance);
    mju_zero(plugin_state, NSTATE);
    return;
  }
  mju_copy(plugin_state, cfg->state0, NSTATE);
}

static void gait_compute(const mjModel* m, mjData* d, int instance, int capability_bit) {
  if (!(capability_bit & mjPLUGIN_ACTUATOR)) return;
  const GaitConfig* cfg = (const GaitConfig*)d->plugin_data[instance];
  if (!cfg) mju_error("%s (instance %d): compute without plugin data", kName, instance);
  const mjtNum* s = d->plugin_state + m->plugin_stateadr[instance];
  if (cfg->law == LAW_SERVO) {
    servo_compute(m, d, cfg, s);
  } else {
    exact_compute(m, d, cfg, s);
  }
}

mjPLUGIN_LIB_INIT(aerobat_gait_constraint) {
  mjpPlugin plugin;
  mjp_defaultPlugin(&plugin);
  plugin.name = kName;
  plugin.capabilityflags |= mjPLUGIN_ACTUATOR;
  plugin.nattribute = NATTRIBUTE;
  plugin.attributes = kAttributes;
  plugin.nstate = gait_nstate;
  plugin.init = gait_init;
  plugin.destroy = gait_destroy;
  plugin.copy = gait_copy;
  plugin.reset = gait_reset;
  plugin.compute = gait_compute;
  mjp_registerPlugin(&plugin);
}
