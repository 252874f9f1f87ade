// Config parsing shared by the aerobat-mj plugins: strict, and every failure names the plugin, the
// key and the value through mju_warning (which MuJoCo turns into the load error), so that a bad
// config is refused at load time with one clear line.  Header-only; each plugin includes it once.

#ifndef AEROBAT_MJ_NATIVE_CONFIG_H_
#define AEROBAT_MJ_NATIVE_CONFIG_H_

#include <errno.h>
#include <math.h>
#include <stdlib.h>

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

#endif  // AEROBAT_MJ_NATIVE_CONFIG_H_
