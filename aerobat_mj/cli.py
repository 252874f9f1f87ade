"""``aerobat``: the command line.  Parses arguments, calls the package, prints.

No physics lives here.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["main", "build_parser"]


class CLIError(Exception):
    """A user-facing error: printed without a traceback, exit status 2."""


def _cmd_info(args: argparse.Namespace) -> int:
    import mujoco

    from . import __version__
    from .model import AerobatIndex, load_model, model_path

    m = load_model(args.model)
    ix = AerobatIndex(m)
    print(f"aerobat-mj {__version__}, MuJoCo {mujoco.__version__}")
    print(f"model {args.model or model_path()}: nq={m.nq} nv={m.nv} nu={m.nu}, "
          f"mass {m.body_subtreemass[ix.body['torso']] * 1e3:.3f} g")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="aerobat", description="The Aerobat flapping bat robot in MuJoCo.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("info", help="print the model card")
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
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CLIError, ValueError, FileNotFoundError, RuntimeError) as err:
        print(f"aerobat {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"aerobat {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
