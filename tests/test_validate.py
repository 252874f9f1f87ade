"""validate(): the MuJoCo path and the independent reference agree (eq. eom_summary both ways)."""

from __future__ import annotations

from aerobat_mj.cli import main
from aerobat_mj.gait import FlappingGait
from aerobat_mj.validate import TOLERANCES, validate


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
    import aerobat_mj.validate as v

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
