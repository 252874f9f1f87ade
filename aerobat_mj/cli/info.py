"""``aerobat info``: the model card (argument parsing and printing only)."""

from __future__ import annotations

import argparse

import numpy as np

from .. import __version__
from .args import fmt, one_line

__all__ = ["register", "model_card"]


def model_card(path: str | None = None) -> str:
    """The ``aerobat info`` text: the model's bodies, joints, actuators, sensors, keyframes and plugins.

    Units: masses in g, inertias in kg·m² (principal, about the body CoM), joint
    ranges in degrees, servo gains kp in N·m/rad and kv in N·m·s/rad.
    """
    import mujoco  # lazy: MuJoCo loads when a command runs, not at `aerobat --help` (see aerobat_mj.cli)

    from ..model import AerobatIndex, load_model, model_path  # lazy: imports MuJoCo

    m = load_model(path)
    ix = AerobatIndex(m)
    name = lambda obj, i: mujoco.mj_id2name(m, obj, i) or f"#{i}"  # noqa: E731
    jtype = {0: "free", 1: "ball", 2: "slide", 3: "hinge"}
    lines = [
        f"aerobat-mj {__version__}, MuJoCo {mujoco.__version__}",
        f"model      {path or model_path()}",
        f"sizes      nq={m.nq} nv={m.nv} nu={m.nu}, {m.nbody - 1} bodies, {m.njnt} joints, "
        f"{m.nsensor} sensors, {m.nkey} keyframes",
        f"options    timestep {m.opt.timestep * 1e3:g} ms, integrator "
        f"{mujoco.mjtIntegrator(m.opt.integrator).name.removeprefix('mjINT_')}, "
        f"gravity [{', '.join(fmt(g) for g in m.opt.gravity)}] m/s²",
        f"mass       {m.body_subtreemass[ix.body['torso']] * 1e3:.3f} g total",
        "bodies     (mass g; principal inertia kg·m²)",
    ]
    for b in range(1, m.nbody):
        inertia = ", ".join(fmt(v, ".3e") for v in m.body_inertia[b])
        lines.append(f"  {name(mujoco.mjtObj.mjOBJ_BODY, b):20s} {m.body_mass[b] * 1e3:9.3f}   [{inertia}]")
    lines.append("joints     (type, axis in the parent body, range deg)")
    for j in range(m.njnt):
        t = jtype.get(int(m.jnt_type[j]), str(m.jnt_type[j]))
        desc = f"  {name(mujoco.mjtObj.mjOBJ_JOINT, j):20s} {t:6s}"
        if t == "hinge":
            ax = ", ".join(fmt(v, "+.0f" if float(v).is_integer() else "+.3f") for v in m.jnt_axis[j])
            rng = (f"[{fmt(np.rad2deg(m.jnt_range[j, 0]), '+.1f')}, {fmt(np.rad2deg(m.jnt_range[j, 1]), '+.1f')}]"
                   if m.jnt_limited[j] else "unlimited")
            desc += f" axis [{ax}]  {rng}"
        lines.append(desc)
    lines.append("actuators  (position servos: kp N·m/rad, kv N·m·s/rad, ctrlrange rad)")
    for a in range(m.nu):
        kp, kv = m.actuator_gainprm[a, 0], -m.actuator_biasprm[a, 2]
        cr = (f"[{fmt(m.actuator_ctrlrange[a, 0], '+.4f')}, {fmt(m.actuator_ctrlrange[a, 1], '+.4f')}]"
              if m.actuator_ctrllimited[a] else "unlimited")
        lines.append(f"  {name(mujoco.mjtObj.mjOBJ_ACTUATOR, a):20s} kp {fmt(kp, '9.5g')}  kv {fmt(kv, '10.5g')}  "
                     f"ctrl {cr}")
    lines.append("sensors")
    for s in range(m.nsensor):
        st = mujoco.mjtSensor(m.sensor_type[s]).name.removeprefix("mjSENS_").lower()
        lines.append(f"  {name(mujoco.mjtObj.mjOBJ_SENSOR, s):20s} {st} ({m.sensor_dim[s]} values)")
    keys = [name(mujoco.mjtObj.mjOBJ_KEY, k) for k in range(m.nkey)]
    lines.append(f"keyframes  {', '.join(keys) if keys else 'none'}")
    lines.append(f"MJCF plugins in this model: {m.nplugin}")
    lines.append(f"native plugins: {_native_status()}")
    return "\n".join(lines)


def _native_status() -> str:
    from .. import native  # lazy: the engine side loads when a command runs (see aerobat_mj.cli)

    try:
        st = native.status()
    except Exception as err:  # a broken optional extension must not break the model card
        return f"unavailable ({type(err).__name__}: {one_line(err)})"
    reason = one_line(st).removeprefix("native plugins ").removeprefix("native plugins: ")
    loaded = getattr(st, "loaded", None)
    if loaded is None:
        return reason
    lib = getattr(st, "library", None)
    return f"{'loaded' if loaded else 'not loaded'} ({reason}{f'; {lib}' if lib and loaded else ''})"


def _cmd_info(args: argparse.Namespace) -> int:
    print(model_card(args.model))
    return 0



def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``info`` subcommand to an argparse subparsers object."""
    s = sub.add_parser("info", help="print the model card (bodies, masses, joints, actuators, sensors)")
    s.add_argument("--model", default=None, help="MJCF path (default: the bundled model)")
    s.set_defaults(func=_cmd_info)
