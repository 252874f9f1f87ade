"""Closed-loop control of the perching manoeuvre (paper Section V, docs/CONTROL.md).

One package, three concerns:

* :mod:`.controllers`: :class:`JointPID` (the paper's PID, through the servos),
  :class:`PerchingAttitudeController` (stop, flip and hold) with
  :class:`AttitudeParams`, :data:`PHASE_TABLE` (``PhaseShiftedGait`` now lives in :mod:`aerobat_mj.gait`);
* :mod:`.criterion`: the flip-and-hold success criterion as one object, :class:`FlipAndHold`
  (:data:`FLIP_AND_HOLD`: its thresholds), judged on a trajectory (:func:`perching_outcome` /
  :class:`PerchingOutcome`, :func:`relative_attitude`) or sample by sample
  (:class:`FlipAndHoldTracker`, the env's); numpy, no simulator;
* :mod:`.runs`: :func:`simulate_controlled`, a closed-loop run on MuJoCo.

Every public name is importable from ``aerobat_mj.control`` as before the split.
"""

from __future__ import annotations

from ..gait import PhaseShiftedGait  # noqa: F401 - its former home; import it from aerobat_mj.gait
from .controllers import (
    PHASE_TABLE,
    PID_PAPER_GAINS,
    AttitudeParams,
    JointPID,
    PerchingAttitudeController,
    anti,
    sym,
)
from .criterion import (
    FLIP_AND_HOLD,
    FlipAndHold,
    FlipAndHoldTracker,
    PerchingOutcome,
    perching_outcome,
    relative_attitude,
    tilt_from_inverted,
)
from .runs import QVEL_LIMIT, simulate_controlled

__all__ = [
    "JointPID",
    "PID_PAPER_GAINS",
    "simulate_controlled",
    "QVEL_LIMIT",
    "perching_outcome",
    "relative_attitude",
    "PerchingOutcome",
    "FlipAndHold",
    "FLIP_AND_HOLD",
    "FlipAndHoldTracker",
    "tilt_from_inverted",
    "PerchingAttitudeController",
    "AttitudeParams",
    "PHASE_TABLE",
    "sym",
    "anti",
]
