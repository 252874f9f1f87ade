// aerobat.strip_aero: strip-integrated quasi-steady aerodynamics of Aerobat's wing plates,
// as a MuJoCo engine plugin with the passive capability.
//
// The native mirror of aerobat_mj/aero.py (the readable reference; tests/test_plugin.py holds the two
// to round-off).  Units: SI (m, m/s, rad/s, N, N*m, kg/m^3); the lift and drag fits take the angle of
// attack in degrees (paper eq. drag_lift_coefficients).
//
// Geometry.  Each body the instance is attached to is a flat plate whose frame W has its origin at
// the plate's root (the elbow), its span along e_r = +z_W (0 .. span) and its chord along
// e_c = +x_W (-chord/2 .. +chord/2, leading edge at +x).  The plate is cut into n_strips spanwise
// strips at the midpoints r_k = (k + 1/2)/N * span; strip k's force acts at its quarter-chord point
// l_k = (chord/4) e_c + r_k e_r and its area is chord*span/N.  The side comes from where the body
// sits in its root body's frame at the reference configuration: a body at +y is a left wing, whose
// aerodynamic normal is e_n = -y_W; a body at -y is a right wing, e_n = +y_W (the mirror image).
//
// Air.  The airfoil velocity of a strip is its point's velocity minus the wind.  The wind is the
// plugin instance's state (plugin_state, 3 numbers, m/s, world frame), set to the `wind` config on
// every reset, so each simulation of a mujoco.batch.Batch or mujoco.rollout may have its own.
//
// Forces.  At every call (every integrator stage: 4 per RK4 step, 1 with Euler, implicit and
// implicitfast) each wing's force and torque about its root are added to qfrc_passive as the
// generalized force J^T [F; tau] (what mj_applyFT computes, here from the dof motion axes cdof of the
// wing's chain, without forming J).  Nothing is overwritten and xfrc_applied is left to the user.
// MuJoCo calls a passive plugin inside mj_passive, after the velocity stage (cvel, subtree_com, xmat
// current); disabling both springs and dampers (mjDSBL_SPRING | mjDSBL_DAMPER) makes it skip passive
// plugins, and with them the air.
//
// Sensor.  The instance is also a sensor plugin (<sensor><plugin instance="..."/></sensor>) whose
// 6 * nwing values are each wing's [force (N), torque about its root (N*m)], world frame, in the
// order of the wing bodies' ids, evaluated at the velocity stage: the wrenches of the state the
// sensors describe, for recording.
//
// The timestep check.  Every MuJoCo integrator applies a passive plugin's force explicitly (the
// implicit ones see no derivative of it), and the air damps the plate's spin about its span axis
// with c = k U, U the airspeed, k = (chord/4)^2 * rho/2 * chord*span * K, K the largest
// dimensionless normal-force slope of the configured reading (6.92 quasi-steady, 2 C_D(90 deg)).
// Explicit integration of that damping on the light spin (inertia I about the span axis: 2.11e-7
// kg*m^2 for Table I's plate) is stable only while h c / I <= 2 (Euler, implicit, implicitfast) or
// 2.785 (RK4, the real-axis limit of its stability region): a world with MuJoCo's default 2 ms step
// diverges within seconds once the robot falls fast enough (docs/PLUGINS.md has the measurements).
// So init refuses a model whose timestep and integrator cannot integrate the air stably up to the
// `airspeed` config, naming what they need; aerobat_mj's own variants, whose steps the package sets
// and validates itself, turn the check off (timestep_check="off").
//
// Threads and copies.  The plugin keeps no global state.  Its configuration, read and checked once
// in init, lives in plugin_data: one copy per mjData (mujoco.rollout and mujoco.batch give each
// thread or member its own mjData), copied by memcpy when MuJoCo copies an mjData.

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#include "config.h"

// ---------------------------------------------------------------------------------------------
// Configuration attributes (MJCF <config key=... value=...>), each read and checked once, in init.

static const char* const kAttributes[] = {
  "model",           // the reading of the paper's equations, a name of kReadings below: "quasi-steady"
                     //   (default) or "paper" (aerobat_mj.aero.READINGS holds the same names)
  "n_strips",        // spanwise strips per wing, integer in [1, 4096]; default 16
  "wind",            // initial air velocity (the reset value of plugin_state), world frame, m/s: three
                     //   numbers; default "-2 0 0" (paper Section V)
  "chord",           // plate chord w_c, m, > 0; default 0.15 (Table I)
  "span",            // plate span w_r, m, > 0; default 0.15 (Table I)
  "density",         // air density rho, kg/m^3, >= 0; default 1.0 (Table I)
  "airspeed",        // the largest airspeed, m/s, > 0, that the timestep check requires the world's
                     //   timestep and integrator to integrate stably; default 15
  "timestep_check",  // "on" (default): refuse a timestep/integrator too coarse for `airspeed`;
                     //   "off": the caller chooses and validates the step (aerobat_mj's own variants)
};
#define NATTRIBUTE ((int)(sizeof(kAttributes) / sizeof(kAttributes[0])))
#define MAX_STRIPS 4096
#define NSTATE 3   // plugin_state: the wind, m/s
#define NPIECE 32  // quasi-steady fits: pieces of tau = tan(alpha/2) in [0, 1]
#define NCHEB 8    // Chebyshev coefficients per piece (degree 7)

// the stability limits of h * (damping / inertia) for an explicitly integrated damping
static const mjtNum kLimitOneStage = 2.0;            // Euler, implicit, implicitfast: |1 - x| <= 1
static const mjtNum kLimitRK4 = 2.785293563405282;  // RK4: |1 - x + x^2/2 - x^3/6 + x^4/24| <= 1

static const char kName[] = "aerobat.strip_aero";

// One instance's configuration and what init derives from it: one block of nbytes (the struct, then
// the arrays its pointers address), so that a copy is one memcpy and a rebase of the pointers.
typedef struct {
  size_t nbytes;      // size of the whole block
  // the config
  int reading;        // the reading: an index of kReadings
  int n_strips;
  mjtNum chord;       // m
  mjtNum span;        // m
  mjtNum density;     // kg/m^3
  mjtNum wind[3];     // reset value of the wind, m/s
  mjtNum airspeed;    // m/s
  int check;          // timestep check on
  // derived
  mjtNum c;           // chordwise lever of the force points, chord/4, m
  mjtNum q;           // 1/2 rho * strip area, kg/m
  mjtNum cl[NPIECE][NCHEB];  // Chebyshev coefficients of C_L(tau) on each piece (quasi-steady)
  mjtNum cd[NPIECE][NCHEB];  // the same for C_D(tau)
  mjtNum spin_inertia;  // smallest plate inertia about its span axis (through its root), kg*m^2
  mjtNum spin_damping;  // largest air damping of that spin per unit airspeed, N*m*s/rad per m/s
  int nwing;          // bodies this instance is attached to
  int nsensor;        // sensors of this instance
  // arrays in the block
  mjtNum* sign;       // (nwing,) +1 left, -1 right: e_n = -sign * y_W
  mjtNum* r;          // (n_strips,) strip radii, m
  int* body;          // (nwing,) body ids
  int* chain;         // (nwing * (nv + 1),) each wing's dofs, from the body up to its root (-1 ended)
  int* sensor_adr;    // (nsensor,) sensordata addresses of this instance's sensors
} AeroConfig;
_Static_assert(offsetof(AeroConfig, nbytes) == 0, "config.h's block helpers read the size first");

// point the arrays into the block that follows the struct (mjtNum arrays first, for alignment)
static void rebase(AeroConfig* cfg, int nv) {
  char* p = (char*)cfg + sizeof(AeroConfig);
  cfg->sign = (mjtNum*)p;
  p += sizeof(mjtNum) * cfg->nwing;
  cfg->r = (mjtNum*)p;
  p += sizeof(mjtNum) * cfg->n_strips;
  cfg->body = (int*)p;
  p += sizeof(int) * cfg->nwing;
  cfg->chain = (int*)p;
  p += sizeof(int) * cfg->nwing * (nv + 1);
  cfg->sensor_adr = (int*)p;
}

static size_t block_size(int nwing, int n_strips, int nsensor, int nv) {
  return sizeof(AeroConfig) + sizeof(mjtNum) * (nwing + n_strips) +
         sizeof(int) * (nwing + nwing * (nv + 1) + nsensor);
}

// the side of body b: the sign of its y coordinate in its root body's frame, hinges at qpos0
static int body_side(const mjModel* m, int b, mjtNum* sign) {
  int root = m->body_rootid[b];
  mjtNum p[3] = {0, 0, 0};
  for (int k = b; k != root && k > 0; k = m->body_parentid[k]) {
    mjtNum rotated[3];
    mju_rotVecQuat(rotated, p, m->body_quat + 4 * k);
    mju_add3(p, rotated, m->body_pos + 3 * k);
  }
  if (b == root || fabs(p[1]) < 1e-9) return -1;
  *sign = p[1] > 0 ? 1.0 : -1.0;
  return 0;
}

// body b's inertia about its span axis e_r = z_W through its origin, kg*m^2
static mjtNum span_axis_inertia(const mjModel* m, int b) {
  mjtNum R[9];
  mju_quat2Mat(R, m->body_iquat + 4 * b);  // columns: principal axes in the body frame
  const mjtNum* I = m->body_inertia + 3 * b;
  const mjtNum* c = m->body_ipos + 3 * b;
  return R[6] * R[6] * I[0] + R[7] * R[7] * I[1] + R[8] * R[8] * I[2] +
         m->body_mass[b] * (c[0] * c[0] + c[1] * c[1]);
}

// ---------------------------------------------------------------------------------------------
// The lift and drag fits (eq. drag_lift_coefficients), alpha in degrees:
//   C_L = 0.225 + 1.58 sin(2.13 alpha - 7.2),  C_D = 1.92 - 1.55 cos(2.04 alpha - 9.82).
// The paper reading evaluates them directly.  In the quasi-steady reading alpha lies in [0, 90]
// degrees, and the fits are evaluated as functions of tau = tan(alpha/2) = |b| / (|v| + |a|) in
// [0, 1], which needs no atan2, sin or cos per strip: each fit is interpolated at Chebyshev nodes
// on NPIECE pieces of tau (degree NCHEB - 1).  Both are analytic in tau (singularities at
// tau = +-i), so the interpolants converge geometrically; at this degree they agree with the
// direct formulas to a few 1e-15 (round-off), which init checks on every model.

static const mjtNum kDeg = 180.0 / mjPI;
static const mjtNum kRad = mjPI / 180.0;

static mjtNum lift_fit(mjtNum alpha_deg) { return 0.225 + 1.58 * sin((2.13 * alpha_deg - 7.2) * kRad); }
static mjtNum drag_fit(mjtNum alpha_deg) { return 1.92 - 1.55 * cos((2.04 * alpha_deg - 9.82) * kRad); }

static void fit_pieces(AeroConfig* cfg) {
  for (int p = 0; p < NPIECE; p++) {
    mjtNum fl[NCHEB], fd[NCHEB];
    for (int k = 0; k < NCHEB; k++) {
      mjtNum x = cos(mjPI * (k + 0.5) / NCHEB);
      mjtNum tau = (p + 0.5 * (x + 1)) / NPIECE;
      mjtNum alpha_deg = 2 * atan(tau) * kDeg;
      fl[k] = lift_fit(alpha_deg);
      fd[k] = drag_fit(alpha_deg);
    }
    for (int j = 0; j < NCHEB; j++) {
      mjtNum sl = 0, sd = 0;
      for (int k = 0; k < NCHEB; k++) {
        mjtNum w = cos(mjPI * j * (k + 0.5) / NCHEB);
        sl += fl[k] * w;
        sd += fd[k] * w;
      }
      mjtNum scale = (j == 0 ? 1.0 : 2.0) / NCHEB;
      cfg->cl[p][j] = scale * sl;
      cfg->cd[p][j] = scale * sd;
    }
  }
}

// C_L and C_D at tau in [0, 1] (Clenshaw's recurrence on the piece holding tau)
static inline void fits_at(const AeroConfig* cfg, mjtNum tau, mjtNum* cl, mjtNum* cd) {
  mjtNum s = tau * NPIECE;
  int p = (int)s;
  if (p > NPIECE - 1) p = NPIECE - 1;
  if (p < 0) p = 0;
  mjtNum x = 2 * (s - p) - 1, x2 = 2 * x;
  const mjtNum* a = cfg->cl[p];
  const mjtNum* b = cfg->cd[p];
  mjtNum l1 = 0, l2 = 0, d1 = 0, d2 = 0;
  for (int j = NCHEB - 1; j >= 1; j--) {
    mjtNum l0 = x2 * l1 - l2 + a[j];
    mjtNum d0 = x2 * d1 - d2 + b[j];
    l2 = l1;
    l1 = l0;
    d2 = d1;
    d1 = d0;
  }
  *cl = x * l1 - l2 + a[0];
  *cd = x * d1 - d2 + b[0];
}

// the interpolants against the direct formulas over [0, 90] degrees; 0 if within round-off
static int check_fits(const AeroConfig* cfg) {
  for (int i = 0; i <= 4096; i++) {
    mjtNum tau = i / 4096.0;
    mjtNum alpha_deg = 2 * atan(tau) * kDeg;
    mjtNum cl, cd;
    fits_at(cfg, tau, &cl, &cd);
    if (fabs(cl - lift_fit(alpha_deg)) > 1e-13 || fabs(cd - drag_fit(alpha_deg)) > 1e-13) return -1;
  }
  return 0;
}

// ---------------------------------------------------------------------------------------------
// One strip's force (mirrors aero._wrench_kernel term by term).

static mjtNum sgn(mjtNum x) { return (x > 0) - (x < 0); }

// The readings of the paper's aerodynamics, each the force on one strip with airfoil velocity
// components a (along e_c) and b (along e_n), m/s, and q = 1/2 rho * area, kg/m: fa along e_c, fb
// along e_n, N; vv is |v_w|^2 with the spanwise part, computed only for a reading that asks for it
// (full_speed).  A reading returns 0 (no force) for a strip it leaves unloaded.  Each mirrors its
// function of aerobat_mj.aero.READINGS term by term; a new reading is one function here and one
// row of kReadings (its name is the "model" config value).
typedef int (*StripForce)(const AeroConfig* cfg, mjtNum q, mjtNum a, mjtNum b, mjtNum vv, mjtNum* fa,
                          mjtNum* fb);

// blade element: chord-normal plane only, alpha = atan2(|b|, |a|) in [0, 90] degrees, drag D along
// -v_w, lift L perpendicular to it and opposing the plate's normal motion: with u = v_w / |v_w|,
// f_a = L sab u_b - D u_a and f_b = -L sab u_a - D u_b, where L, D = q |v_w|^2 C_L, C_D (the
// reference's form; here |v_w|^2 / |v_w| is folded in)
static int quasi_steady_force(const AeroConfig* cfg, mjtNum q, mjtNum a, mjtNum b, mjtNum vv, mjtNum* fa,
                              mjtNum* fb) {
  mjtNum ab = a * a + b * b;
  if (ab <= 0) return 0;
  mjtNum sp = sqrt(ab);
  mjtNum cl, cd;
  fits_at(cfg, fabs(b) / (sp + fabs(a)), &cl, &cd);
  mjtNum sab = sgn(b) * (a >= 0 ? 1.0 : -1.0);
  mjtNum qs = q * sp;
  *fa = qs * (sab * cl * b - cd * a);
  *fb = -qs * (sab * cl * a + cd * b);
  return 1;
}

// eq. aerodynamic_formulation_2 literally: signed alpha, full |v_w|^2
static int paper_force(const AeroConfig* cfg, mjtNum q, mjtNum a, mjtNum b, mjtNum vv, mjtNum* fa,
                       mjtNum* fb) {
  mjtNum al = atan2(b, a) * kDeg;
  mjtNum cl = lift_fit(al), cd = drag_fit(al);
  *fa = -q * vv * cd * sgn(a);
  *fb = q * vv * cl;
  return 1;
}

typedef struct {
  const char* name;    // the "model" config value (and the key of aerobat_mj.aero.READINGS)
  StripForce force;    // the strip force
  int full_speed;      // it needs vv, |v_w|^2 with the spanwise part
} Reading;

static const Reading kReadings[] = {
  {"quasi-steady", quasi_steady_force, 0},
  {"paper", paper_force, 1},
};
#define NREADING ((int)(sizeof(kReadings) / sizeof(kReadings[0])))

static inline int strip_force(const AeroConfig* cfg, mjtNum q, mjtNum a, mjtNum b, mjtNum vv,
                              mjtNum* fa, mjtNum* fb) {
  return kReadings[cfg->reading].force(cfg, q, a, b, vv, fa, fb);
}

// The largest normal-force slope K = -d fb / d b / (q U) over the angle of attack, at airspeed
// U = 1 in the chord plane (dimensionless; central differences every 0.1 degree, +-90 included; the
// grid skips b = 0, alpha = 0 and 180 degrees, where the quasi-steady lift flips its sign with b).
static mjtNum normal_slope_max(const AeroConfig* cfg) {
  const int n = 3600;
  const mjtNum e = 1e-6;
  mjtNum best = 0;
  for (int i = 1; i < n; i++) {
    if (2 * i == n) continue;
    mjtNum alpha = (-180.0 + i * (360.0 / n)) * kRad;
    mjtNum a = cos(alpha), b = sin(alpha), fa, fp, fm;
    strip_force(cfg, 1.0, a, b + e, a * a + (b + e) * (b + e), &fa, &fp);
    strip_force(cfg, 1.0, a, b - e, a * a + (b - e) * (b - e), &fa, &fm);
    mjtNum k = -(fp - fm) / (2 * e);
    if (k > best) best = k;
  }
  return best;
}

// force (world, N) and torque about the wing origin (world, N*m) of one wing
static void wing_wrench(const AeroConfig* cfg, const mjtNum* R, const mjtNum v0[3],
                        const mjtNum w[3], mjtNum s, const mjtNum wind[3],
                        mjtNum force[3], mjtNum torque[3]) {
  // columns of the row-major rotation matrix: e_c = x_W, e_y = y_W, e_r = z_W; e_n = -s*y_W
  mjtNum ec[3] = {R[0], R[3], R[6]};
  mjtNum ey[3] = {R[1], R[4], R[7]};
  mjtNum er[3] = {R[2], R[5], R[8]};
  mjtNum en[3] = {-s * ey[0], -s * ey[1], -s * ey[2]};
  const mjtNum c = cfg->c, q = cfg->q;

  // v_w,k = A + r_k B with A = v0 + c (w x e_c) - wind and B = w x e_r
  mjtNum wxec[3], B[3], A[3];
  mju_cross(wxec, w, ec);
  mju_cross(B, w, er);
  for (int i = 0; i < 3; i++) A[i] = v0[i] + c * wxec[i] - wind[i];
  mjtNum Aa = mju_dot3(A, ec), Ab = mju_dot3(A, en);
  mjtNum Ba = mju_dot3(B, ec), Bb = mju_dot3(B, en);
  mjtNum AA = mju_dot3(A, A), AB = mju_dot3(A, B), BB = mju_dot3(B, B);

  mjtNum Fa = 0, Fb = 0, Ma = 0, Mb = 0;
  for (int j = 0; j < cfg->n_strips; j++) {
    mjtNum rj = cfg->r[j];
    mjtNum a = Aa + rj * Ba;  // airfoil velocity along e_c
    mjtNum b = Ab + rj * Bb;  // airfoil velocity along e_n
    mjtNum fa, fb;
    mjtNum vv = kReadings[cfg->reading].full_speed ? AA + 2.0 * rj * AB + rj * rj * BB : 0;
    if (!strip_force(cfg, q, a, b, vv, &fa, &fb)) continue;
    Fa += fa;
    Fb += fb;
    Ma += fa * rj;
    Mb += fb * rj;
  }
  // sum of l_k x F_k with e_c x e_n = -s z_W, e_r x e_c = y_W, e_r x e_n = s x_W
  for (int i = 0; i < 3; i++) {
    force[i] = Fa * ec[i] + Fb * en[i];
    torque[i] = -s * c * Fb * er[i] + Ma * ey[i] + s * Mb * ec[i];
  }
}

// ---------------------------------------------------------------------------------------------
// init: the config, the wings, the sensors and the timestep check, into one block.

// the config keys into cfg (the struct on the stack; init copies it into the block); 0 on success
static int read_config(const mjModel* m, int instance, AeroConfig* cfg) {
  static const double kWind[3] = {-2.0, 0.0, 0.0};
  int nocheck;
  const char* names[NREADING];
  for (int i = 0; i < NREADING; i++) names[i] = kReadings[i].name;
  if (config_read_name(m, instance, kName, "model", names, NREADING, &cfg->reading) ||
      config_read_int(m, instance, kName, "n_strips", 16, 1, MAX_STRIPS, &cfg->n_strips) ||
      config_read_numbers(m, instance, kName, "wind", 3, kWind, CONFIG_FINITE,
                          "three finite numbers (m/s, world frame), e.g. \"-2 0 0\"", cfg->wind) ||
      config_read_number(m, instance, kName, "chord", 0.15, CONFIG_POSITIVE, &cfg->chord) ||
      config_read_number(m, instance, kName, "span", 0.15, CONFIG_POSITIVE, &cfg->span) ||
      config_read_number(m, instance, kName, "density", 1.0, CONFIG_NONNEGATIVE, &cfg->density) ||
      config_read_number(m, instance, kName, "airspeed", 15.0, CONFIG_POSITIVE, &cfg->airspeed) ||
      config_read_choice(m, instance, kName, "timestep_check", "on", "off", &nocheck)) {
    return -1;
  }
  cfg->check = !nocheck;
  return 0;
}

// x rounded down to 3 significant digits (a bound that stays a bound once printed with %.3g)
static mjtNum floor3(mjtNum x) {
  if (!(x > 0) || !isfinite(x)) return x;
  mjtNum unit = pow(10.0, floor(log10(x)) - 2);
  return floor(x / unit) * unit;
}

// refuse a timestep and integrator that cannot integrate the air stably up to cfg->airspeed
static int check_timestep(const mjModel* m, int instance, const AeroConfig* cfg) {
  if (!cfg->check || cfg->spin_damping <= 0) return 0;
  const mjtNum h = m->opt.timestep;
  const int integrator = m->opt.integrator;
  const mjtNum limit = integrator == mjINT_RK4 ? kLimitRK4 : kLimitOneStage;
  const mjtNum rate = cfg->spin_damping * cfg->airspeed / cfg->spin_inertia;  // 1/s at `airspeed`
  if (h * rate <= limit) return 0;
  mju_warning("%s (instance %d): the world's timestep %g s with integrator %s integrates the air on "
              "the wings stably only up to %.3g m/s airspeed, below config airspeed %g m/s: the air "
              "needs timestep <= %.3g s with Euler, implicit or implicitfast, or <= %.3g s with RK4 "
              "(docs/PLUGINS.md)", kName, instance, h, config_integrator_name(integrator),
              floor3(limit * cfg->spin_inertia / (cfg->spin_damping * h)), cfg->airspeed,
              floor3(kLimitOneStage / rate), floor3(kLimitRK4 / rate));
  return -1;
}

static AeroConfig* make_config(const mjModel* m, int instance) {
  AeroConfig head;
  memset(&head, 0, sizeof(head));
  if (read_config(m, instance, &head)) return NULL;
  for (int b = 0; b < m->nbody; b++) head.nwing += m->body_plugin[b] == instance;
  for (int i = 0; i < m->nsensor; i++) {
    head.nsensor += m->sensor_type[i] == mjSENS_PLUGIN && m->sensor_plugin[i] == instance;
  }
  if (head.nwing == 0) {
    mju_warning("%s (instance %d): attached to no body; put <plugin instance=\"...\"/> inside each "
                "wing's <body>", kName, instance);
    return NULL;
  }
  head.nbytes = block_size(head.nwing, head.n_strips, head.nsensor, m->nv);
  AeroConfig* cfg = malloc(head.nbytes);
  if (!cfg) {
    mju_warning("%s (instance %d): out of memory", kName, instance);
    return NULL;
  }
  memcpy(cfg, &head, sizeof(head));
  rebase(cfg, m->nv);

  int k = 0;
  cfg->spin_inertia = INFINITY;
  for (int b = 0; b < m->nbody; b++) {
    if (m->body_plugin[b] != instance) continue;
    if (body_side(m, b, cfg->sign + k)) {
      const char* name = mj_id2name(m, mjOBJ_BODY, b);
      mju_warning("%s (instance %d): cannot tell the side of body '%s': a wing must sit off its "
                  "root body's x-z plane (+y: left, -y: right)", kName, instance, name ? name : "?");
      free(cfg);
      return NULL;
    }
    // the dofs that move this body: its own and its ancestors', nearest first
    int* ch = cfg->chain + k * (m->nv + 1);
    int n = 0;
    for (int bb = b; bb > 0 && n == 0; bb = m->body_parentid[bb]) {
      if (m->body_dofnum[bb] > 0) {
        for (int j = m->body_dofadr[bb] + m->body_dofnum[bb] - 1; j >= 0; j = m->dof_parentid[j]) {
          ch[n++] = j;
        }
      }
    }
    ch[n] = -1;
    cfg->body[k++] = b;
    mjtNum inertia = span_axis_inertia(m, b);
    if (inertia < cfg->spin_inertia) cfg->spin_inertia = inertia;
  }
  for (int i = 0, j = 0; i < m->nsensor; i++) {
    if (m->sensor_type[i] == mjSENS_PLUGIN && m->sensor_plugin[i] == instance) {
      cfg->sensor_adr[j++] = m->sensor_adr[i];
    }
  }

  for (int j = 0; j < cfg->n_strips; j++) {
    cfg->r[j] = (j + 0.5) / cfg->n_strips * cfg->span;
  }
  cfg->c = 0.25 * cfg->chord;
  cfg->q = 0.5 * cfg->density * (cfg->chord * cfg->span) / cfg->n_strips;
  fit_pieces(cfg);
  if (check_fits(cfg)) {
    mju_warning("%s: internal error: the lift/drag interpolants miss the fits", kName);
    free(cfg);
    return NULL;
  }
  // the spin's damping per unit airspeed: every strip's force point sits chord/4 off the span axis
  cfg->spin_damping = cfg->c * cfg->c * (cfg->q * cfg->n_strips) * normal_slope_max(cfg);
  if (check_timestep(m, instance, cfg)) {
    free(cfg);
    return NULL;
  }
  return cfg;
}

// ---------------------------------------------------------------------------------------------
// Plugin callbacks.

static int aero_nsensordata(const mjModel* m, int instance, int sensor_id) {
  (void)sensor_id;
  int n = 0;
  for (int b = 0; b < m->nbody; b++) n += m->body_plugin[b] == instance;
  return 6 * n;
}

static int aero_nstate(const mjModel* m, int instance) {
  (void)m;
  (void)instance;
  return NSTATE;
}

static int aero_init(const mjModel* m, mjData* d, int instance) {
  return config_store_block(d, instance, make_config(m, instance));
}

static void aero_destroy(mjData* d, int instance) { config_free_block(d, instance); }

// MuJoCo calls copy after mj_copyData has given dest back its own plugin_data (made by its init):
// make it a copy of src's, reusing dest's block when it has the same size.  Allocation failure is
// an error (mju_error), never an instance left without its data.
static void aero_copy(mjData* dest, const mjModel* m, const mjData* src, int instance) {
  const AeroConfig* from = (const AeroConfig*)src->plugin_data[instance];
  AeroConfig* to = (AeroConfig*)config_copy_target(dest, src, instance, kName);
  if (!to) return;
  memcpy(to, from, from->nbytes);
  rebase(to, m->nv);
  dest->plugin_data[instance] = (uintptr_t)to;
}

// the wind from the config stored by init (never re-parsed); reset must not fail, so a missing
// plugin_data (which MuJoCo never passes after a successful init) zeroes the wind with a warning
static void aero_reset(const mjModel* m, mjtNum* plugin_state, void* plugin_data, int instance) {
  (void)m;
  const AeroConfig* cfg = (const AeroConfig*)plugin_data;
  if (!cfg) {
    mju_warning("%s (instance %d): reset without plugin data; wind set to 0", kName, instance);
    mju_zero3(plugin_state);
    return;
  }
  mju_copy3(plugin_state, cfg->wind);
}

static void aero_compute(const mjModel* m, mjData* d, int instance, int capability_bit) {
  const AeroConfig* cfg = (const AeroConfig*)d->plugin_data[instance];
  if (!cfg) mju_error("%s (instance %d): compute without plugin data", kName, instance);
  mjtNum* sensor = NULL;
  if (capability_bit & mjPLUGIN_SENSOR) {
    if (cfg->nsensor == 0) return;
    sensor = d->sensordata + cfg->sensor_adr[0];
  } else if (!(capability_bit & mjPLUGIN_PASSIVE)) {
    return;
  }
  const mjtNum* wind = d->plugin_state + m->plugin_stateadr[instance];
  for (int k = 0; k < cfg->nwing; k++) {
    int b = cfg->body[k];
    const mjtNum* cvel = d->cvel + 6 * b;  // [angular, linear at the root's subtree CoM], world
    const mjtNum* com = d->subtree_com + 3 * m->body_rootid[b];
    const mjtNum* origin = d->xpos + 3 * b;
    mjtNum offset[3], wxd[3], v0[3];
    mju_sub3(offset, origin, com);
    mju_cross(wxd, cvel, offset);
    mju_add3(v0, cvel + 3, wxd);  // velocity of the wing origin
    mjtNum force[3], torque[3];
    wing_wrench(cfg, d->xmat + 9 * b, v0, cvel, cfg->sign[k], wind, force, torque);
    if (sensor) {
      mju_copy3(sensor + 6 * k, force);
      mju_copy3(sensor + 6 * k + 3, torque);
    } else {
      // qfrc_j += cdof_j . [tau_c; F], tau_c the moment about the c-frame origin (the root's
      // subtree CoM, where cdof is expressed): tau_c = tau + (origin - com) x F
      mjtNum tc[3];
      mju_cross(tc, offset, force);
      mju_addTo3(tc, torque);
      for (const int* j = cfg->chain + k * (m->nv + 1); *j >= 0; j++) {
        const mjtNum* cd = d->cdof + 6 * (*j);
        d->qfrc_passive[*j] += mju_dot3(cd, tc) + mju_dot3(cd + 3, force);
      }
    }
  }
  // every further sensor of this instance holds the same wrenches
  for (int i = 1; sensor && i < cfg->nsensor; i++) {
    mju_copy(d->sensordata + cfg->sensor_adr[i], sensor, 6 * cfg->nwing);
  }
}

mjPLUGIN_LIB_INIT(aerobat_strip_aero) {
  mjpPlugin plugin;
  mjp_defaultPlugin(&plugin);
  plugin.name = kName;
  plugin.capabilityflags |= mjPLUGIN_PASSIVE | mjPLUGIN_SENSOR;
  plugin.needstage = mjSTAGE_VEL;
  plugin.nattribute = NATTRIBUTE;
  plugin.attributes = kAttributes;
  plugin.nstate = aero_nstate;
  plugin.nsensordata = aero_nsensordata;
  plugin.init = aero_init;
  plugin.destroy = aero_destroy;
  plugin.copy = aero_copy;
  plugin.reset = aero_reset;
  plugin.compute = aero_compute;
  mjp_registerPlugin(&plugin);
}
