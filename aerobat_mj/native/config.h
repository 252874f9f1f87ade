// Helpers shared by the aerobat-mj plugins: strict config readers and the integrator facts the
// plugins' init checks use.  Every reader failure names the plugin, the instance, the key and the
// value through mju_warning (which MuJoCo turns into the load error) and returns -1, init's failure
// code, so a bad config is refused when the model compiles or an mjData is made, with one line.
// Header-only (static functions); each plugin source includes it once.

#ifndef AEROBAT_MJ_NATIVE_CONFIG_H_
#define AEROBAT_MJ_NATIVE_CONFIG_H_

#include <errno.h>
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

// report an invalid config value; returns -1 (init's failure code)
static int config_fail(const char* plugin, int instance, const char* key, const char* value,
                       const char* expected) {
  mju_warning("%s (instance %d): config %s=\"%s\" is invalid: expected %s", plugin, instance, key,
              value, expected);
  return -1;
}

static int config_blank(const char* s) {
  for (; *s; s++) {
    if (*s != ' ' && *s != '\t' && *s != '\n' && *s != '\r') return 0;
  }
  return 1;
}

// parse exactly n finite numbers separated by white space; returns 0 on success
static int config_numbers(const char* s, mjtNum* out, int n) {
  const char* p = s;
  for (int i = 0; i < n; i++) {
    char* end = NULL;
    errno = 0;
    double v = strtod(p, &end);
    if (end == p || errno == ERANGE || !isfinite(v)) return -1;
    out[i] = v;
    p = end;
  }
  return config_blank(p) ? 0 : -1;
}

// the value of a declared key, or NULL if it is unset or empty
static const char* config_value(const mjModel* m, int instance, const char* key) {
  const char* v = mj_getPluginConfig(m, instance, key);
  return (v == NULL || v[0] == '\0') ? NULL : v;
}

// what each number of a config value must satisfy
typedef enum { CONFIG_FINITE = 0, CONFIG_NONNEGATIVE, CONFIG_POSITIVE } ConfigBound;

static int config_within(mjtNum v, ConfigBound bound) {
  return bound == CONFIG_POSITIVE ? v > 0 : (bound == CONFIG_NONNEGATIVE ? v >= 0 : 1);
}

// n numbers from key (dflt[0..n) when unset), each within bound; "expected" names the right form
static int config_read_numbers(const mjModel* m, int instance, const char* plugin, const char* key,
                               int n, const double* dflt, ConfigBound bound, const char* expected,
                               mjtNum* out) {
  const char* v = config_value(m, instance, key);
  if (!v) {
    for (int i = 0; i < n; i++) out[i] = dflt[i];
    return 0;
  }
  int ok = config_numbers(v, out, n) == 0;
  for (int i = 0; ok && i < n; i++) ok = config_within(out[i], bound);
  return ok ? 0 : config_fail(plugin, instance, key, v, expected);
}

// one number from key (dflt when unset), within bound
static int config_read_number(const mjModel* m, int instance, const char* plugin, const char* key,
                              double dflt, ConfigBound bound, mjtNum* out) {
  static const char* const expected[] = {"one finite number", "one finite number >= 0",
                                         "one finite number > 0"};
  return config_read_numbers(m, instance, plugin, key, 1, &dflt, bound, expected[bound], out);
}

// an integer in [lo, hi] from key (dflt when unset)
static int config_read_int(const mjModel* m, int instance, const char* plugin, const char* key,
                           int dflt, int lo, int hi, int* out) {
  const char* v = config_value(m, instance, key);
  if (!v) {
    *out = dflt;
    return 0;
  }
  char* end = NULL;
  errno = 0;
  long n = strtol(v, &end, 10);
  if (end == v || errno == ERANGE || !config_blank(end) || n < lo || n > hi) {
    char expected[64];
    snprintf(expected, sizeof(expected), "an integer in [%d, %d]", lo, hi);
    return config_fail(plugin, instance, key, v, expected);
  }
  *out = (int)n;
  return 0;
}

// one of two words from key: *out = 0 for first (also when unset), 1 for second
static int config_read_choice(const mjModel* m, int instance, const char* plugin, const char* key,
                              const char* first, const char* second, int* out) {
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
  return config_fail(plugin, instance, key, v, expected);
}

// A name among n (names[0] the default for a key left unset) into *out (its index); 0 on success,
// else -1 after a one-line message listing the names.
static int config_read_name(const mjModel* m, int instance, const char* plugin, const char* key,
                            const char* const* names, int n, int* out) {
  const char* v = config_value(m, instance, key);
  if (!v) {
    *out = 0;
    return 0;
  }
  for (int i = 0; i < n; i++) {
    if (strcmp(v, names[i]) == 0) {
      *out = i;
      return 0;
    }
  }
  char expected[256];
  size_t len = 0;
  expected[0] = '\0';
  for (int i = 0; i < n && len < sizeof(expected); i++) {
    len += (size_t)snprintf(expected + len, sizeof(expected) - len, "%s\"%s\"", i == 0 ? "" : (i + 1 == n ? " or " : ", "),
                            names[i]);
  }
  return config_fail(plugin, instance, key, v, expected);
}

// ---------------------------------------------------------------------------------------------
// plugin_data blocks.  Each plugin keeps one self-contained block per mjData (its config struct, whose
// first member is the block's size in bytes, then the arrays its pointers address), made in init.

// Store ``block`` (NULL: init failed) as the instance's plugin_data; the init callback's return value.
static int config_store_block(mjData* d, int instance, void* block) {
  if (!block) return -1;
  d->plugin_data[instance] = (uintptr_t)block;
  return 0;
}

// The destroy callback: free the instance's block.
static void config_free_block(mjData* d, int instance) {
  free((void*)d->plugin_data[instance]);
  d->plugin_data[instance] = 0;
}

// For the copy callback (MuJoCo calls it after mj_copyData has given dest back its own plugin_data, made
// by its init): dest's block to copy src's into, dest's own when it has src's size, else a new one (the
// old one freed), or NULL when dest already holds src's block.  A source without data or an allocation
// failure is an error (mju_error), never an instance left without its data.
static void* config_copy_target(mjData* dest, const mjData* src, int instance, const char* plugin) {
  const size_t* from = (const size_t*)src->plugin_data[instance];
  size_t* to = (size_t*)dest->plugin_data[instance];
  if (!from) mju_error("%s (instance %d): copying an mjData that has no plugin data", plugin, instance);
  if (to == from) return NULL;
  if (!to || *to != *from) {
    free(to);
    dest->plugin_data[instance] = 0;
    to = (size_t*)malloc(*from);
    if (!to) mju_error("%s (instance %d): out of memory copying the plugin data", plugin, instance);
  }
  return to;
}

// the name of an integrator, as MJCF writes it
static const char* config_integrator_name(int integrator) {
  switch (integrator) {
    case mjINT_EULER: return "Euler";
    case mjINT_RK4: return "RK4";
    case mjINT_IMPLICIT: return "implicit";
    case mjINT_IMPLICITFAST: return "implicitfast";
    default: return "unknown";
  }
}

#endif  // AEROBAT_MJ_NATIVE_CONFIG_H_
