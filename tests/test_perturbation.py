"""aerobat_mj.perturbation: one definition of the Monte-Carlo perturbations and of how a case changes a run.

The sampling rule itself is tested against the committed control-study cases in tests/test_studies.py;
here: the one definition is the one every user has (the study, the env, the script), and each way a
case changes a run, against an independent construction.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from aerobat_mj import envs, perturbation, studies
from aerobat_mj.gait import FlappingGait, PhaseShiftedGait
from aerobat_mj.model import BODY_NAMES

ROOT = Path(__file__).resolve().parent.parent


def test_one_definition_for_study_env_and_script():
    assert studies.Distribution is perturbation.Distribution is envs.Distribution
    assert studies.features is perturbation.features
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import control_study as script
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    assert script.Distribution is perturbation.Distribution


def test_model_fields_scale_each_body_by_name(model):
    """Each named body's mass and inertia times its factor (one product), every other body untouched;
    the base model is not changed by perturbed_model."""
    case = perturbation.Distribution(seed=3).draw(4)
    mass0, inertia0 = model.body_mass.copy(), model.body_inertia.copy()
    pm = perturbation.perturbed_model(model, case)
    assert np.array_equal(model.body_mass, mass0) and np.array_equal(model.body_inertia, inertia0)
    scaled = set()
    for name, s in zip(BODY_NAMES, case["mass_scale"], strict=True):
        b = model.body(name).id
        scaled.add(b)
        assert pm.body_mass[b] == mass0[b] * s and np.array_equal(pm.body_inertia[b], inertia0[b] * s)
    others = [b for b in range(model.nbody) if b not in scaled]
    assert np.array_equal(pm.body_mass[others], mass0[others])
    assert set(perturbation.model_fields(model, case)) == set(perturbation.MODEL_FIELDS)
    # the nominal case changes nothing
    nominal = perturbation.perturbed_model(model, perturbation.Distribution().draw(0))
    assert np.array_equal(nominal.body_mass, mass0) and np.array_equal(nominal.body_inertia, inertia0)


def test_shifted_gait_wind_and_noise_of_a_case():
    case = perturbation.Distribution(seed=1).draw(2)
    base = FlappingGait.paper()
    g = perturbation.shifted_gait(case)
    assert isinstance(g, PhaseShiftedGait) and g.shift == case["phase_shift"] / base.frequency_hz
    t = 0.3137
    for a, b in zip(g(t), base(t + case["phase_shift"] * base.period), strict=True):
        assert np.array_equal(a, b)
    assert perturbation.wind(case).tolist() == case["wind"]
    n = perturbation.sensor_noise(case)
    assert n == {"noise_attitude": float(np.deg2rad(case["noise_attitude_deg"])), "noise_rate": case["noise_rate"],
                 "seed": case["noise_seed"]}


def test_physics_key_ignores_only_the_sensors():
    d = perturbation.Distribution()
    case = d.sample(np.random.default_rng(0))
    key = perturbation.physics_key(case)
    assert perturbation.physics_key({**case, "noise_seed": 5, "noise_rate": 3.0}) == key
    for field, value in (("mass_scale", case["mass_scale"] * 1.01), ("wind", case["wind"] + 0.1),
                         ("phase_shift", case["phase_shift"] + 0.01)):
        assert perturbation.physics_key({**case, field: value}) != key, field


def test_override_case_checks_every_field():
    case = perturbation.Distribution().sample(np.random.default_rng(1))
    out = perturbation.override_case(case, {"wind": [1, 2, 3], "noise_seed": 7, "case": 12})
    assert out["wind"].tolist() == [1.0, 2.0, 3.0] and out["noise_seed"] == 7 and "case" not in out
    assert out["mass_scale"] is case["mass_scale"]          # unchanged fields are kept as they are
    for bad, word in (({"gust": 1.0}, "gust"), ({"mass_scale": [1.0] * 4}, "mass_scale"),
                      ({"mass_scale": [1.0, 1.0, -1.0, 1.0, 1.0]}, "positive"), ({"noise_rate": -1.0}, "noise_rate"),
                      ({"noise_seed": 1.5}, "noise_seed"), ({"wind": [np.nan, 0, 0]}, "wind"), ("x", "dict")):
        with pytest.raises(ValueError, match=word) as err:
            perturbation.override_case(case, bad)
        assert "\n" not in str(err.value)
    assert perturbation.override_case(case, {"phase_shift": -0.25})["phase_shift"] == -0.25


def test_nominal_zeroes_every_spread():
    n = perturbation.Distribution.nominal(wind=(1.0, 2.0, 3.0))
    assert all(getattr(n, f) == 0 for f in ("mass_spread", "wind_spread", "phase_spread", "noise_attitude_deg",
                                            "noise_rate", "t0_spread"))
    s = n.sample(np.random.default_rng(2))
    assert s["mass_scale"].tolist() == [1.0] * 5 and s["wind"].tolist() == [1.0, 2.0, 3.0] and s["phase_shift"] == 0
