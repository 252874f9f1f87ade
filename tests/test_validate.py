"""validate(): the MuJoCo path and the independent reference agree (eq. eom_summary both ways)."""

from __future__ import annotations

import aerobat_mj.validate as v
from aerobat_mj.cli import main
from aerobat_mj.gait import FlappingGait
from aerobat_mj.validate import COST_REL_TOLERANCE, TOLERANCES, ValidationReport, cost_tolerance, validate


def test_two_simulators_agree_on_the_paper_gait():
    rep = validate(FlappingGait.paper(), duration=0.3, n_states=100)
    assert rep.ok, str(rep)
    assert rep.attitude_rad < 1e-6 and rep.position_m < 1e-6
    assert rep.so3_error < 1e-12


def test_agreement_with_the_literal_aero_reading():
    rep = validate(duration=0.1, aero="paper", n_states=10)
    assert rep.ok, str(rep)


def test_report_detects_a_real_difference():
    """A different wind in one simulator only must fail the comparison (the check can fail)."""
    orig = v.ref.simulate_reference

    def wrong_wind(*a, **k):
        k["wind"] = (-2.5, 0.0, 0.0)
        return orig(*a, **k)

    v.ref.simulate_reference = wrong_wind
    try:
        rep = validate(duration=0.1, n_states=2)
    finally:
        v.ref.simulate_reference = orig
    assert not rep.ok and "position_m" in rep.failures


def test_cli_exit_status(tmp_path, capsys):
    assert main(["validate", "--duration", "0.05", "--states", "5", "--quiet", "--json",
                 str(tmp_path / "v.json")]) == 0
    assert "validation passed" in capsys.readouterr().out
    assert (tmp_path / "v.json").exists()
    assert set(TOLERANCES) <= set(__import__("json").loads((tmp_path / "v.json").read_text()))


def test_cost_difference_has_a_tolerance_and_can_fail():
    """cost_rel is judged: within the RK4 truncation bound passes, beyond it fails (and is printed)."""
    assert cost_tolerance(2e-4) == COST_REL_TOLERANCE and cost_tolerance(4e-4) == 16 * COST_REL_TOLERANCE
    base = dict(settings={"cost_duration": 2.0}, **{k: 0.0 for k in TOLERANCES})
    good = ValidationReport(cost_mujoco=1.0, cost_reference=1.0005, cost_rel=5e-4, cost_tolerance=1e-3, **base)
    bad = ValidationReport(cost_mujoco=1.0, cost_reference=1.002, cost_rel=2e-3, cost_tolerance=1e-3, **base)
    assert good.ok and "cost_rel" in bad.failures and not bad.ok
    assert "FAIL" in str(bad) and "cost_rel" in str(bad)
    assert bad.to_json()["cost_tolerance"] == 1e-3
    # without a cost comparison there is nothing to judge
    assert ValidationReport(**base).ok


def test_short_cost_comparison_passes_and_a_wrong_wind_fails_it():
    rep = validate(duration=0.05, n_states=2, cost_duration=0.1)
    assert rep.cost_tolerance == COST_REL_TOLERANCE and rep.ok, str(rep)
    orig = v.ref.simulate_reference

    def wrong_wind(*a, **k):
        k["wind"] = (-2.5, 0.0, 0.0)
        return orig(*a, **k)

    v.ref.simulate_reference = wrong_wind
    try:
        rep = validate(duration=0.05, n_states=2, cost_duration=0.1)
    finally:
        v.ref.simulate_reference = orig
    assert "cost_rel" in rep.failures, str(rep)
