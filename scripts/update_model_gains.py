"""Regenerate the servo gains in models/aerobat.xml from the step they must be stable at.

    python scripts/update_model_gains.py [--timestep 0.002] [--check]

The rule (docs/REPRODUCTION.md, "The model file's servos"):

* every hinge gets kp = Ī·ω₀² (the position actuator's ``kp``) and a damping
  2ζ·Ī·ω₀ with ζ = 1, written as the hinge's joint ``damping`` (not as the
  actuator's ``kv``: MuJoCo's Euler integrator treats joint damping implicitly
  but actuator kv explicitly; implicitfast treats both implicitly).  Ī is the
  joint-space effective inertia at the paper gait's mean pose, as in
  :func:`aerobat_mj.constraint.pd_gains`;
* with these gains the servo system's fastest mode, over the poses inside the
  ``ctrlrange`` box, is ω_fast = r·ω₀ with r = max √λ_max(Λ(q)⁻¹·diag(Ī))
  (Λ the hinge-space inertia with the torso floating; r ≈ 66, set by the
  arm's 4e-9 kg·m² spin inertia, which is all that the mediolateral and
  feathering servos turn against each other when an elbow is straight);
* ω₀ is chosen so that ω_fast·h = 1 at the reference step h: half the
  explicit stiffness limit ω·h < 2.  The default h is MuJoCo's default 2 ms
  (the step of a world the robot is attached into), so the file is stable at
  any step up to 2 ms.

``--check`` exits 1 (one line) if the file's gains differ from the rule, and
writes nothing.  The ctrlranges are read from the file, not written.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

import mujoco
import numpy as np

from aerobat_mj._atomic import atomic_output
from aerobat_mj.constraint import pd_gains
from aerobat_mj.model import AerobatIndex, load_model, model_path

FAMILIES = ("plunge", "mediolateral", "elbow", "feathering")
REFERENCE_TIMESTEP = 0.002
"""MuJoCo's default timestep, s: the file's servos are matched to it."""
DAMPING_RATIO = 1.0
MODE_MARGIN = 1.0
"""ω_fast·h at the reference step (the explicit stiffness limit is 2)."""
N_POSES = 4000
SEED = 0


def fastest_mode_ratio(model: mujoco.MjModel, inertia: np.ndarray, *, n_poses: int = N_POSES,
                       seed: int = SEED) -> float:
    """r = max over sampled poses of √λ_max(Λ(q)⁻¹·diag(inertia)), dimensionless.

    Poses are uniform in the actuators' ctrlrange box (paper order), plus the
    box's centre and the model's keyframes.  ``inertia`` (8,) kg·m², paper order.
    """
    ix = AerobatIndex(model)
    lo, hi = model.actuator_ctrlrange[ix.actuator_id].T
    rng = np.random.default_rng(seed)
    poses = [rng.uniform(lo, hi) for _ in range(n_poses)] + [0.5 * (lo + hi)]
    poses += [ix.joints(model.key_qpos[k]) for k in range(model.nkey)]
    d = mujoco.MjData(model)
    M = np.zeros((model.nv, model.nv))
    worst = 0.0
    for th in poses:
        d.qpos[:] = model.qpos0
        ix.set_joints(d.qpos, th)
        mujoco.mj_fwdPosition(model, d)
        mujoco.mj_fullM(model, d, M)
        Lam_inv = np.linalg.inv(M)[np.ix_(ix.dof_adr, ix.dof_adr)]
        worst = max(worst, float(np.linalg.eigvals(Lam_inv * inertia[None, :]).real.max()))
    return math.sqrt(worst)


def file_gains(model: mujoco.MjModel,
               timestep: float = REFERENCE_TIMESTEP) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The rule: (kp (8,) N·m/rad, joint damping (8,) N·m·s/rad, ω₀/2π in Hz, r), paper order."""
    _, _, inertia = pd_gains(model)
    r = fastest_mode_ratio(model, inertia)
    w0 = MODE_MARGIN / (r * timestep)
    return inertia * w0 * w0, 2.0 * DAMPING_RATIO * inertia * w0, w0 / (2.0 * math.pi), r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timestep", type=float, default=REFERENCE_TIMESTEP,
                    help="the step the servos must be stable at, s (default MuJoCo's 0.002)")
    ap.add_argument("--check", action="store_true", help="only compare the file with the rule")
    args = ap.parse_args()
    if not (math.isfinite(args.timestep) and 0 < args.timestep <= 0.01):
        sys.exit(f"--timestep must be in (0, 0.01] s, got {args.timestep!r}")
    path = Path(model_path())
    model = load_model(path)
    kp, damping, f0, r = file_gains(model, args.timestep)
    ix = AerobatIndex(model)
    if args.check:
        ok = (np.allclose(model.actuator_gainprm[ix.actuator_id, 0], kp, rtol=1e-4)
              and np.allclose(model.dof_damping[ix.dof_adr], damping, rtol=1e-4))
        if not ok:
            sys.exit(f"{path}: servo gains differ from the rule at h = {args.timestep:g} s; "
                     "run scripts/update_model_gains.py")
        print(f"{path}: gains follow the rule ({f0:.3g} Hz at h = {args.timestep:g} s)")
        return
    text = path.read_text()
    for k, fam in enumerate(FAMILIES):
        pat = (rf'(<default class="{fam}">\s*<joint axis="[^"]*") damping="[^"]*"'
               rf'(/>\s*<position )kp="[^"]*"')
        text, n = re.subn(pat, rf'\g<1> damping="{damping[k]:.5g}"\g<2>kp="{kp[k]:.5g}"', text)
        if n != 1:
            sys.exit(f"could not find the {fam} default class (joint damping, position kp) in {path}")
    for pat, new in ((r"ω₀ = 2π·[0-9.]+ Hz", f"ω₀ = 2π·{f0:.3g} Hz"), (r"r·ω₀, r = [0-9.]+", f"r·ω₀, r = {r:.0f}"),
                     (r"ω·h = [0-9.]+ at h = [0-9.]+ ms", f"ω·h = {MODE_MARGIN:g} at h = {args.timestep * 1e3:g} ms")):
        text, n = re.subn(pat, new, text)
        if n != 1:
            sys.exit(f"could not find the note matching {pat!r} in {path}")
    with atomic_output(path) as tmp:
        tmp.write_text(text)
    print(f"wrote gains for h = {args.timestep:g} s (ω₀ = 2π·{f0:.3g} Hz) into {path}")


if __name__ == "__main__":
    main()
