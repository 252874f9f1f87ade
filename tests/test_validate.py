"""validate(): the MuJoCo path and the independent reference agree (eq. eom_summary both ways)."""

from __future__ import annotations

import pytest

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


# ----------------------------------------------------------------------------
# the report as printed, long checks refused, progress
# ----------------------------------------------------------------------------

def _report(**kw) -> ValidationReport:
    base = dict(settings={"duration": 0.3, "aero": "quasi-steady", "wind": [-2.0, 0.0, 0.0], "timestep": 2e-4,
                          "n_strips": 16, "n_states": 100, "cost_duration": 2.0},
                **{k: 0.3 * tol for k, tol in TOLERANCES.items()})
    base.update(kw)
    return ValidationReport(**base)


def test_report_lines_are_readable_and_show_the_scaled_limits():
    sens = {"mujoco": {"perturbation_rad_s": 1e-9, "position_separation_at_end_m": 4.7e-10, "growth_factor": 7.9e6,
                       "cost_change_rel": 1.2e-12},
            "reference": {"perturbation_rad_s": 1e-9, "position_separation_at_end_m": 4.8e-10,
                          "growth_factor": 7.9e6, "cost_change_rel": 1.0e-12},
            "mujoco_vs_reference_position_at_end_m": 3.0e-11}
    rep = _report(cost_mujoco=1.0, cost_reference=1.0, cost_rel=4e-12, cost_tolerance=1e-3, sensitivity=sens)
    text = rep.format(0.1)
    assert "{" not in text and "}" not in text, text  # no Python dicts
    assert "(limit 1e-11 = 1e-10 × 0.1)" in text and "(limit 0.0001 = 1e-03 × 0.1)" in text
    assert "MuJoCo:     position 4.70e-10 m apart" in text and "reference:  position 4.80e-10 m" in text
    assert "unperturbed: 3.00e-11 m apart" in text
    # every difference is 0.3 × its limit: it passes at scale 1 and fails at 0.1, and the printed verdict agrees
    assert rep.failures_at(1.0) == [] and set(rep.failures_at(0.1)) == set(TOLERANCES)
    assert text.count("FAIL") == len(TOLERANCES) and rep.format(1.0).count("FAIL") == 0
    assert rep.limits(0.1)["cost_rel"] == 1e-4


def test_long_checks_are_refused_before_anything_runs():
    with pytest.raises(ValueError, match=r"^duration 100 s makes the reference model simulate 100 s.*allow_long=True"):
        validate(duration=100)
    with pytest.raises(ValueError, match=r"^cost_duration 15 s .* 30 s"):
        validate(cost_duration=15)
    with pytest.raises(ValueError, match=r"^n_states 100000 "):
        validate(n_states=100_000)
    with pytest.raises(ValueError, match="duration must be a positive"):
        validate(duration=float("nan"))
    assert v.reference_sim_seconds(0.3, 2.0) == 4.0 and v.reference_sim_seconds(0.3) == 0.3
    # the bound is the paper's check (4 simulated seconds of the reference model) five times
    assert v.MAX_REFERENCE_SIM_S == 5 * v.reference_sim_seconds(0.3, 2.0)


def test_progress_reports_the_estimate_then_every_phase():
    lines: list[str] = []
    rep = validate(duration=0.01, n_states=2, cost_duration=0.01, progress=lines.append)
    assert rep.ok, str(rep)
    assert lines[0].startswith("validate: about ") and "per simulated second" in lines[0]
    starts = [ln for ln in lines if ln.endswith(" ...")]
    assert [s.split(":")[0] for s in starts] == ["static checks", "MuJoCo", "reference model", "MuJoCo again, initial torso rate pushed by 1e-09 rad/s", "reference model again, pushed"]
    assert sum(ln.strip().startswith("done in") for ln in lines) == len(starts)
    assert set(rep.phase_wall_s) == {"static", "mujoco", "reference", "mujoco_perturbed", "reference_perturbed"}
    assert sum(rep.phase_wall_s.values()) <= rep.wall_time_s
