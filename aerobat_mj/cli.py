"""``aerobat``: the command line.  Parses arguments, calls the package, prints.

No physics lives here.  Exit status: 0 success, 1 a check failed (``validate``),
2 a user error (bad argument or input file; one line on stderr, no traceback),
3 an internal error (one line asking for a report; the traceback with
``--debug`` or ``AEROBAT_DEBUG=1``), 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback

import numpy as np

__all__ = ["main", "build_parser", "model_card", "CLIError", "Parser"]

EXIT_USER_ERROR = 2
EXIT_INTERNAL_ERROR = 3


class CLIError(Exception):
    """A user-facing error: printed without a traceback, exit status 2."""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``aerobat <cmd>: error: … (see --help)``."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


USER_ERRORS: tuple[type[BaseException], ...] = (CLIError, ValueError, OSError, RuntimeError, MemoryError,
                                                 argparse.ArgumentTypeError, argparse.ArgumentError)
"""Exceptions a user can cause (bad values, files, a diverging run, no EGL): one line, exit 2.
OSError covers FileNotFoundError, PermissionError, IsADirectoryError, a full disk;
json.JSONDecodeError is a ValueError."""


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _split_debug(argv: list[str] | None) -> tuple[list[str], bool]:
    """``argv`` without ``--debug`` (accepted anywhere before ``--``), and whether tracebacks are wanted."""
    args = list(sys.argv[1:] if argv is None else argv)
    end = args.index("--") if "--" in args else len(args)
    debug = "--debug" in args[:end]
    args = [a for a in args[:end] if a != "--debug"] + args[end:]
    return args, debug or os.environ.get("AEROBAT_DEBUG", "") not in ("", "0")


def model_card(path: str | None = None) -> str:
    """The ``aerobat info`` text: the model's bodies, joints, actuators, sensors, keyframes and plugins.

    Units: masses in g, inertias in kg·m² (principal, about the body CoM), joint
    ranges in degrees, servo gains kp in N·m/rad and kv in N·m·s/rad.
    """
    import mujoco

    from . import __version__
    from .model import AerobatIndex, load_model, model_path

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
        f"gravity [{', '.join(f'{g:g}' for g in m.opt.gravity)}] m/s²",
        f"mass       {m.body_subtreemass[ix.body['torso']] * 1e3:.3f} g total",
        "bodies     (mass g; principal inertia kg·m²)",
    ]
    for b in range(1, m.nbody):
        inertia = ", ".join(f"{v:.3e}" for v in m.body_inertia[b])
        lines.append(f"  {name(mujoco.mjtObj.mjOBJ_BODY, b):20s} {m.body_mass[b] * 1e3:9.3f}   [{inertia}]")
    lines.append("joints     (type, axis in the parent body, range deg)")
    for j in range(m.njnt):
        t = jtype.get(int(m.jnt_type[j]), str(m.jnt_type[j]))
        desc = f"  {name(mujoco.mjtObj.mjOBJ_JOINT, j):20s} {t:6s}"
        if t == "hinge":
            ax = ", ".join(f"{v:+.0f}" if float(v).is_integer() else f"{v:+.3f}" for v in m.jnt_axis[j])
            rng = (f"[{np.rad2deg(m.jnt_range[j, 0]):+.1f}, {np.rad2deg(m.jnt_range[j, 1]):+.1f}]"
                   if m.jnt_limited[j] else "unlimited")
            desc += f" axis [{ax}]  {rng}"
        lines.append(desc)
    lines.append("actuators  (position servos: kp N·m/rad, kv N·m·s/rad, ctrlrange rad)")
    for a in range(m.nu):
        kp, kv = m.actuator_gainprm[a, 0], -m.actuator_biasprm[a, 2]
        cr = (f"[{m.actuator_ctrlrange[a, 0]:+.4f}, {m.actuator_ctrlrange[a, 1]:+.4f}]"
              if m.actuator_ctrllimited[a] else "unlimited")
        lines.append(f"  {name(mujoco.mjtObj.mjOBJ_ACTUATOR, a):20s} kp {kp:9.5g}  kv {kv:10.5g}  ctrl {cr}")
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
    try:
        from . import native  # type: ignore[attr-defined]
    except ImportError:
        return "not available"
    try:
        st = native.status()
    except Exception as err:  # a broken optional extension must not break the model card
        return f"unavailable ({type(err).__name__}: {_one_line(err)})"
    reason = _one_line(st).removeprefix("native plugins ").removeprefix("native plugins: ")
    loaded = getattr(st, "loaded", None)
    if loaded is None:
        return reason
    lib = getattr(st, "library", None)
    return f"{'loaded' if loaded else 'not loaded'} ({reason}{f'; {lib}' if lib and loaded else ''})"


def _cmd_info(args: argparse.Namespace) -> int:
    print(model_card(args.model))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="aerobat", description="The Aerobat flapping bat robot in MuJoCo.",
               epilog="Exit status: 0 ok, 1 a check failed, 2 a user error, 3 an internal error. "
                      "--debug (or AEROBAT_DEBUG=1) shows tracebacks.")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of any error (also accepted after the command; or AEROBAT_DEBUG=1)")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    s = sub.add_parser("info", help="print the model card (bodies, masses, joints, actuators, sensors)")
    s.add_argument("--model", default=None, help="MJCF path (default: the bundled model)")
    s.set_defaults(func=_cmd_info)
    from . import cli_commands

    cli_commands.register(sub)
    for name in ("cli_render", "cli_validate", "cli_optimize", "cli_control"):
        try:
            mod = __import__(f"{__package__}.{name}", fromlist=["register"])
        except ModuleNotFoundError:
            continue
        mod.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run ``aerobat`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv, debug = _split_debug(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    cmd = f"aerobat {args.command}"
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{cmd}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed by the reader (`aerobat ... | head`): not an error to report
        try:  # point stdout at /dev/null so that the interpreter's final flush is silent
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    except USER_ERRORS as err:
        if debug:
            traceback.print_exc()
        msg = _one_line(err) or type(err).__name__
        if isinstance(err, MemoryError):
            msg = "out of memory" + (f" ({msg})" if msg != "MemoryError" else "")
        print(f"{cmd}: error: {msg}", file=sys.stderr)
        return EXIT_USER_ERROR
    except Exception as err:
        if debug:
            traceback.print_exc()
        print(f"{cmd}: internal error ({type(err).__name__}: {_one_line(err)}); please report it, "
              f"with the traceback from `aerobat --debug {args.command} ...` or AEROBAT_DEBUG=1", file=sys.stderr)
        return EXIT_INTERNAL_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
