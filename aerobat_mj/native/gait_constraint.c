// aerobat.gait_constraint: the paper's joint-acceleration (nonholonomic) constraint, as a MuJoCo
// engine plugin with the actuator capability.
//
// The native mirror of aerobat_mj/constraint.py (ExactConstraint, ClosedLoopTarget) and
// aerobat_mj/gait.py (FlappingGait, PerchingOffset): tests/test_gait_plugin.py holds the two to
// round-off.  Units: SI (s, rad, rad/s, rad/s^2, N*m); the config takes angles in degrees, as the
// paper's k1 and k2 do.
//
// What it does.  The instance drives eight hinge actuators, declared in the paper's joint order
// [plunge, mediolateral, elbow, feathering], left wing then right.  At every call (every integrator
// stage) it evaluates the commanded joint acceleration theta_ddot_c(t) and writes the exact Lagrange
// multiplier (eq. lagrangian_multiplier, with the corrected sign of docs/REPRODUCTION.md section 1 row 1)
//     lambda = (J M^-1 J^T)^-1 (theta_ddot_c - J M^-1 (tau - h))
// as the actuators' forces, so that the hinges follow theta_ddot_c exactly.  tau is every other
// generalized force: qfrc_passive (springs, dampers and passive plugins such as aerobat.strip_aero),
// qfrc_applied and xfrc_applied; h is qfrc_bias.  Both are current when MuJoCo calls actuator plugins
// (after the velocity stage, before qfrc_actuator is assembled).  The instance's actuators must be
// the only actuators on the robot, and the robot must have no contacts, joint limits or equality
// constraints: their forces are computed after actuation, so a lambda computed here could not account
// for them.  Such a model is refused at load time with a message saying which.
//
// The commanded acceleration.  theta_r(t) is the flapping gait of eq. desired_trajectory,
//     theta_j(t) = mean_j + A_j cos(2 pi f t + phi_j)    (phi_p = 0; right wing = left wing),
// plus, when perching is on, the triangular offset of eq. offset_trajectory (+d on the left, and
// -d ("paper" symmetry) or +d ("mirror") on the right, rising over [t0, t0+T), falling over
// [t0+T, t0+2T)).  The target is either open loop, theta_ddot_c = theta_ddot_r, or the closed loop of
// eq. optimization_2_constraints, theta_ddot_c = [theta_ddot_r] - kp (theta - theta_r)
// - kd (theta_dot - theta_dot_r), the bracket present with feedforward on.
//
// Per-simulation gaits.  All gait parameters live in the instance's plugin_state (layout below),
// set from the config on every reset: one mujoco.batch.Batch can hold a whole population of gaits,
// each member's state row carrying its own (aerobat_mj.constraint.gait_state writes it).
//
// The servo law (law="servo").  The same instance can instead drive the hinges as the package's PD
// mode does: eight position servos whose command is the gait with velocity and acceleration
// feed-forward (servo_compute below; the gains are per-simulation state too, so perturbed members
// carry their own).  It is an ordinary actuator: none of the exact law's structure checks apply.
//
// The plugin keeps no global state: its configuration lives in plugin_data, one copy per mjData.

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#include "config.h"

static const char kName[] = "aerobat.gait_constraint";

// ---------------------------------------------------------------------------------------------
// Configuration attributes: the reset value of the state; each checked once, in init.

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
  "law",          // "exact" (default: the Lagrange multiplier) or "servo" (position servos, below)
  "servo_kp",     // servo law: eight position gains, N*m/rad, > 0 (paper order); required with it
  "servo_inertia",  // servo law: eight acceleration feed-forward inertias, kg*m^2, >= 0; default 0
};
#define NATTRIBUTE ((int)(sizeof(kAttributes) / sizeof(kAttributes[0])))
#define NJOINT 8

// plugin_state layout (NSTATE numbers per instance)
enum {
  S_K1 = 0,          // 11: k1 in radians
  S_FREQ = 11,       // Hz
  S_PERCH = 12,      // 0 or 1
  S_T0 = 13,         // s
  S_T = 14,          // s
  S_D = 15,          // 4: offset amplitudes, rad
  S_RIGHT = 19,      // sign of the offset on the right wing: -1 paper, +1 mirror
  S_CLOSED = 20,     // 0 open loop, 1 closed loop
  S_KP = 21,         // 1/s^2
  S_KD = 22,         // 1/s
  S_FF = 23,         // 0 or 1
  S_SKP = 24,        // 8: servo law's position gains, N*m/rad
  S_SI = 32,         // 8: servo law's feed-forward inertias, kg*m^2
  NSTATE = 40
};

static const double kPaperK1[11] = {-75.3, -16.2, -50.7, -9.2, 45.0, 17.3, 27.2, 29.1,
                                    -91.0, -112.0, -92.5};
static const double kPaperD[4] = {-55.7, 0.0, 0.0, -16.6};

enum { LAW_EXACT = 0, LAW_SERVO = 1 };

typedef struct {
  int law;               // LAW_EXACT or LAW_SERVO
  int actuator[NJOINT];  // actuator ids, paper order
  int out[NJOINT];       // their actuator_force addresses
  int dof[NJOINT];       // hinge dof addresses
  int qadr[NJOINT];      // hinge qpos addresses
  mjtNum gear[NJOINT];   // transmission gears (force = lambda / gear)
  int nother;            // dofs that are not the eight hinges (nv - 8)
  int* other;            // their addresses (nother,)
  mjtNum* scratch;       // (2 nv^2 + 3 nv,) work space of compute (plugin_data is per thread)
} GaitConfig;

// ---------------------------------------------------------------------------------------------
// Config parsing.


static int read_vector(const mjModel* m, int instance, const char* key, int n, const double* dflt,
                       mjtNum* out, const char* expected) {
  const char* v = config_value(m, instance, key);
  if (!v) {
    for (int i = 0; i < n; i++) out[i] = dflt[i];
    return 0;
  }
  return config_numbers(v, out, n) ? config_fail(kName, instance, key, v, expected) : 0;
}

static int read_scalar(const mjModel* m, int instance, const char* key, double dflt, int positive,
                       mjtNum* out) {
  const char* v = config_value(m, instance, key);
  if (!v) {
    *out = dflt;
    return 0;
  }
  if (config_numbers(v, out, 1) || (positive > 0 && *out <= 0) || (positive == 0 && *out < 0)) {
    return config_fail(kName, instance, key, v, positive > 0 ? "one finite number > 0" :
                positive == 0 ? "one finite number >= 0" : "one finite number");
  }
  return 0;
}

static int read_choice(const mjModel* m, int instance, const char* key, const char* first,
                       const char* second, int* out) {
  const char* v = config_value(m, instance, key);
  if (!v || strcmp(v, first) == 0) {
    *out = 0;
    return 0;
  }
  if (strcmp(v, second) == 0) {
    *out = 1;
    return 0;
  }
  char expected[128];
  snprintf(expected, sizeof(expected), "\"%s\" or \"%s\"", first, second);
  return config_fail(kName, instance, key, v, expected);
}

// the state's reset value from the config, and the law (LAW_EXACT or LAW_SERVO); 0 on success
static int config_state(const mjModel* m, int instance, mjtNum* s, int* law_out) {
  const mjtNum deg = mjPI / 180.0;
  int perch, mirror, closed, noff, law;
  if (read_vector(m, instance, "k1", 11, kPaperK1, s + S_K1, "eleven numbers (degrees)") ||
      read_scalar(m, instance, "frequency", 10.0, 1, s + S_FREQ) ||
      read_choice(m, instance, "perching", "off", "on", &perch) ||
      read_scalar(m, instance, "t0", 1.0724, -1, s + S_T0) ||
      read_scalar(m, instance, "T", 0.2, 1, s + S_T) ||
      read_vector(m, instance, "d", 4, kPaperD, s + S_D, "four numbers (degrees)") ||
      read_choice(m, instance, "symmetry", "paper", "mirror", &mirror) ||
      read_choice(m, instance, "target", "open", "closed", &closed) ||
      read_scalar(m, instance, "kp", 120.0, 0, s + S_KP) ||
      read_scalar(m, instance, "kd", 120.0, 0, s + S_KD) ||
      read_choice(m, instance, "feedforward", "true", "false", &noff) ||
      read_choice(m, instance, "law", "exact", "servo", &law)) {
    return -1;
  }
  static const double kZero[NJOINT] = {0};
  if (law == LAW_SERVO && !config_value(m, instance, "servo_kp")) {
    return config_fail(kName, instance, "servo_kp", "(unset)",
                       "eight position gains > 0, N*m/rad, with law=\"servo\"");
  }
  if (read_vector(m, instance, "servo_kp", NJOINT, kZero, s + S_SKP, "eight numbers > 0 (N*m/rad)") ||
      read_vector(m, instance, "servo_inertia", NJOINT, kZero, s + S_SI, "eight numbers >= 0 (kg*m^2)")) {
    return -1;
  }
  for (int k = 0; k < NJOINT; k++) {
    if (law == LAW_SERVO && !(s[S_SKP + k] > 0)) {
      return config_fail(kName, instance, "servo_kp", config_value(m, instance, "servo_kp"),
                         "eight numbers > 0 (N*m/rad)");
    }
    if (!(s[S_SI + k] >= 0)) {
      return config_fail(kName, instance, "servo_inertia", config_value(m, instance, "servo_inertia"),
                         "eight numbers >= 0 (kg*m^2)");
    }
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
// Structure checks: what the exact lambda needs of the model.

static int refuse(int instance, const char* why) {
  mju_warning("%s (instance %d): %s", kName, instance, why);
  return -1;
}

static void free_gait(GaitConfig* cfg) {
  if (!cfg) return;
  free(cfg->scratch);
  free(cfg->other);
  free(cfg);
}

static GaitConfig* make_config(const mjModel* m, int instance) {
  mjtNum state[NSTATE];
  int law;
  if (config_state(m, instance, state, &law)) return NULL;

  GaitConfig* cfg = calloc(1, sizeof(GaitConfig));
  if (cfg) cfg->law = law;
  const int nv1 = m->nv > 0 ? m->nv : 1;
  if (cfg) cfg->scratch = malloc(sizeof(mjtNum) * (2 * nv1 * nv1 + 3 * nv1));
  if (cfg) cfg->other = malloc(sizeof(int) * nv1);
  if (!cfg || !cfg->scratch || !cfg->other) {
    if (cfg) {
      free(cfg->scratch);
      free(cfg->other);
    }
    free(cfg);
    refuse(instance, "out of memory");
    return NULL;
  }
  int n = 0;
  for (int a = 0; a < m->nactuator; a++) {
    if (m->actuator_plugin[a] != instance) continue;
    if (n == NJOINT) {
      refuse(instance, "drives more than 8 actuators; it needs exactly the 8 hinges in paper order");
      free_gait(cfg);
      return NULL;
    }
    int j = m->actuator_trnid[2 * a];
    if (m->actuator_trntype[a] != mjTRN_JOINT || j < 0 || m->jnt_type[j] != mjJNT_HINGE ||
        m->actuator_outnum[a] != 1) {
      refuse(instance, "each of its actuators must act on one hinge joint (joint transmission)");
      free_gait(cfg);
      return NULL;
    }
    cfg->actuator[n] = a;
    cfg->out[n] = m->actuator_outadr[a];
    cfg->dof[n] = m->jnt_dofadr[j];
    cfg->qadr[n] = m->jnt_qposadr[j];
    cfg->gear[n] = m->actuator_gear[6 * m->actuator_outadr[a]];
    if (cfg->gear[n] == 0) {
      refuse(instance, "an actuator has gear 0");
      free_gait(cfg);
      return NULL;
    }
    n++;
  }
  if (n != NJOINT) {
    refuse(instance, "needs exactly 8 actuators (the hinges in paper order: plunge, mediolateral, "
                     "elbow, feathering, left then right)");
    free_gait(cfg);
    return NULL;
  }
  for (int v = 0; v < m->nv; v++) {
    int hinge = 0;
    for (int k = 0; k < NJOINT; k++) hinge |= cfg->dof[k] == v;
    if (!hinge) cfg->other[cfg->nother++] = v;
  }
  if (cfg->nother != m->nv - NJOINT) {
    refuse(instance, "two of its actuators drive the same hinge");
    free_gait(cfg);
    return NULL;
  }
  // the servo law is an ordinary actuator: contacts, limits, equalities and other actuators are fine
  if (cfg->law == LAW_SERVO) return cfg;
  // the robot: the tree holding the hinges
  int root = m->body_rootid[m->jnt_bodyid[m->actuator_trnid[2 * cfg->actuator[0]]]];
  if (m->neq > 0) {
    refuse(instance, "the model has equality constraints, whose forces the exact lambda cannot "
                     "include; remove them, or use the PD servos (constraint='pd')");
    free_gait(cfg);
    return NULL;
  }
  for (int j = 0; j < m->njnt; j++) {
    if (m->jnt_limited[j] && m->body_rootid[m->jnt_bodyid[j]] == root) {
      refuse(instance, "a joint of the robot is limited; joint-limit forces would break the exact "
                       "lambda: make the robot's joints unlimited (limited=\"false\")");
      free_gait(cfg);
      return NULL;
    }
  }
  for (int g = 0; g < m->ngeom; g++) {
    if (m->body_rootid[m->geom_bodyid[g]] == root && (m->geom_contype[g] || m->geom_conaffinity[g])) {
      refuse(instance, "a geom of the robot can collide; contact forces would break the exact "
                       "lambda: set contype=\"0\" conaffinity=\"0\" on the robot's geoms");
      free_gait(cfg);
      return NULL;
    }
  }
  for (int p = 0; p < m->npair; p++) {
    int b1 = m->geom_bodyid[m->pair_geom1[p]], b2 = m->geom_bodyid[m->pair_geom2[p]];
    if (m->body_rootid[b1] == root || m->body_rootid[b2] == root) {
      refuse(instance, "a contact pair involves the robot; contact forces would break the exact lambda");
      free_gait(cfg);
      return NULL;
    }
  }
  for (int a = 0; a < m->nactuator; a++) {
    if (m->actuator_plugin[a] == instance || m->actuator_trntype[a] != mjTRN_JOINT) continue;
    int j = m->actuator_trnid[2 * a];
    if (j >= 0 && m->body_rootid[m->jnt_bodyid[j]] == root) {
      refuse(instance, "another actuator acts on the robot; the exact constraint must be the only "
                       "one (remove the servos, as models/aerobat_flight.xml does)");
      free_gait(cfg);
      return NULL;
    }
  }
  return cfg;
}

// ---------------------------------------------------------------------------------------------
// theta_ddot_c (mirrors gait.FlappingGait, gait.PerchingOffset and constraint.ClosedLoopTarget).

static void reference(const mjtNum* s, mjtNum t, mjtNum th[NJOINT], mjtNum thd[NJOINT],
                      mjtNum thdd[NJOINT]) {
  const mjtNum w = 2.0 * mjPI * s[S_FREQ];
  for (int k = 0; k < NJOINT; k++) {
    int j = k % 4;
    mjtNum phase = j == 0 ? 0.0 : s[S_K1 + 8 + j - 1];
    mjtNum amp = s[S_K1 + 4 + j];
    mjtNum arg = w * t + phase;
    mjtNum c = cos(arg), sn = sin(arg);
    th[k] = amp * c + s[S_K1 + j];
    thd[k] = -(amp * w) * sn;
    thdd[k] = -(amp * w * w) * c;
  }
  if (s[S_PERCH] != 0) {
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
}

static void commanded(const mjModel* m, const mjData* d, const GaitConfig* cfg, const mjtNum* s,
                      mjtNum thdd_c[NJOINT]) {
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
// Plugin callbacks.

static int gait_nstate(const mjModel* m, int instance) {
  (void)m;
  (void)instance;
  return NSTATE;
}

static int gait_init(const mjModel* m, mjData* d, int instance) {
  GaitConfig* cfg = make_config(m, instance);
  if (!cfg) return -1;
  d->plugin_data[instance] = (uintptr_t)cfg;
  return 0;
}

static void gait_destroy(mjData* d, int instance) {
  free_gait((GaitConfig*)d->plugin_data[instance]);
  d->plugin_data[instance] = 0;
}

static void gait_copy(mjData* dest, const mjModel* m, const mjData* src, int instance) {
  (void)src;
  free_gait((GaitConfig*)dest->plugin_data[instance]);
  dest->plugin_data[instance] = (uintptr_t)make_config(m, instance);
}

static void gait_reset(const mjModel* m, mjtNum* plugin_state, void* plugin_data, int instance) {
  (void)plugin_data;
  int law;
  if (config_state(m, instance, plugin_state, &law)) mju_zero(plugin_state, NSTATE);
}

// The servo law: each hinge's actuator is a position servo on the gait,
//     force = kp (u - theta),  u = theta_r + (kv/kp) theta_dot_r + (I/kp) theta_ddot_r,
// the command of aerobat_mj.constraint.pd_command, with the gait taken at t + h/2 (h the timestep):
// with one stage per step (Euler, implicit, implicitfast) that is the zero-order hold of the command
// at the step's midpoint that the package's Python PD loop sets as ctrl.  The servo's damping
// -kv theta_dot is the hinge's joint damping (dof_damping, read here as kv), so that the implicit
// integrators treat it implicitly, as they would a position actuator's kv.
static void servo_compute(const mjModel* m, mjData* d, const GaitConfig* cfg, const mjtNum* s) {
  mjtNum th[NJOINT], thd[NJOINT], thdd[NJOINT];
  reference(s, d->time + 0.5 * m->opt.timestep, th, thd, thdd);
  for (int k = 0; k < NJOINT; k++) {
    mjtNum kp = s[S_SKP + k], kv = m->dof_damping[cfg->dof[k]];
    mjtNum u = th[k] + (kv / kp) * thd[k] + (s[S_SI + k] / kp) * thdd[k];
    d->actuator_force[cfg->out[k]] = (kp * u + (-kp) * d->qpos[cfg->qadr[k]]) / cfg->gear[k];
  }
}

static void gait_compute(const mjModel* m, mjData* d, int instance, int capability_bit) {
  if (!(capability_bit & mjPLUGIN_ACTUATOR)) return;
  const GaitConfig* cfg = (const GaitConfig*)d->plugin_data[instance];
  if (!cfg) return;
  const mjtNum* s = d->plugin_state + m->plugin_stateadr[instance];
  if (cfg->law == LAW_SERVO) {
    servo_compute(m, d, cfg, s);
    return;
  }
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
  commanded(m, d, cfg, s, a);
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
