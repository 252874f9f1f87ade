"""Regenerate the servo gains in models/aerobat.xml from aerobat_mj.constraint.pd_gains.

    python scripts/update_model_gains.py [--bandwidth 320]

The gains are kp = I·ω², kv = 2ζ·I·ω with I the joint-space effective inertia
at the paper gait's mean pose (see aerobat_mj/constraint.py).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from aerobat_mj.constraint import DEFAULT_BANDWIDTH_HZ, pd_gains
from aerobat_mj.model import load_model, model_path

FAMILIES = ("plunge", "mediolateral", "elbow", "feathering")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--bandwidth", type=float, default=DEFAULT_BANDWIDTH_HZ, help="servo bandwidth, Hz")
    args = ap.parse_args()
    path = Path(model_path())
    kp, kv, _ = pd_gains(load_model(), bandwidth_hz=args.bandwidth)
    text = path.read_text()
    for k, fam in enumerate(FAMILIES):
        pat = rf'(<default class="{fam}">\s*<joint axis="[^"]*"/>\s*<position )kp="[^"]*" kv="[^"]*"'
        text, n = re.subn(pat, rf'\g<1>kp="{kp[k]:.5g}" kv="{kv[k]:.5g}"', text)
        if n != 1:
            raise SystemExit(f"could not find the {fam} default class in {path}")
    text = re.sub(r"a \d+(\.\d+)? Hz, critically damped bandwidth", f"a {args.bandwidth:g} Hz, critically damped bandwidth", text)
    path.write_text(text)
    print(f"wrote gains for {args.bandwidth:g} Hz into {path}")


if __name__ == "__main__":
    main()
