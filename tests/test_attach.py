"""The model files attached into someone else's world (``MjSpec.attach``; the world keeps its own
options, by default a 2-ms step and Euler): stable for 10 s, or refused when MuJoCo runs the plugins'
init (model compilation, MjData creation) with one line naming the plugin, the world's timestep and
integrator, and what they need.

The rule (docs/PLUGINS.md, aerobat_mj/native/strip_aero.c).  Every MuJoCo integrator applies a
passive plugin's force explicitly, and the air damps the wing plate's spin about its span axis with
c = k·U, U the airspeed, k = (chord/4)²·ρ/2·chord·span·K, K the largest normal-force slope of the
strip model (quasi-steady: 2·C_D(90°) = 6.92).  Explicit integration of that damping on the plate's
light spin (I = 2.11e-7 kg·m², Table I) is stable only while h·k·U/I ≤ 2 (Euler, implicit,
implicitfast: |1 − x| ≤ 1) or ≤ 2.785 (RK4: the real-axis end of its stability region).  Measured:
in the 2-ms Euler world the velocity update first has an eigenvalue below −1 (−1.05, a feathering
hinge's mode) at 0.506 s, when the falling robot's airspeed (≈ 5 m/s) is well past the 1.9 m/s the
rule admits at 2 ms; the state is NaN nine steps later.  aerobat_aero.xml asks for 15 m/s and aerobat_flight.xml for 20 m/s
(``native.FILE_AIRSPEED``), so the default world is refused.
"""

from __future__ import annotations

import re

import mujoco
import numpy as np
import pytest

from aerobat_mj import aero, native, simulate
from aerobat_mj.model import aero_model_xml, flight_model_xml, load_aero_model, model_path
from aerobat_mj.params import PAPER

pytestmark = [pytest.mark.skipif(not native.available(), reason=f"native plugins: {native.status()}"),
              pytest.mark.filterwarnings("ignore:Attach conflict")]

FILES = ("aerobat.xml", "aerobat_aero.xml", "aerobat_flight.xml")
INTEGRATORS = {"Euler": mujoco.mjtIntegrator.mjINT_EULER, "RK4": mujoco.mjtIntegrator.mjINT_RK4,
               "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}
REFUSAL = re.compile(r"aerobat\.strip_aero \(instance \d+\): the world's timestep (\S+) s with integrator (\S+) "
                     r"integrates the air on the wings stably only up to (\S+) m/s airspeed, below config "
                     r"airspeed (\S+) m/s: the air needs timestep <= (\S+) s with Euler, implicit or "
                     r"implicitfast, or <= (\S+) s with RK4 \(docs/PLUGINS\.md\)$")
RK4_LIMIT = 2.785293563405282
"""The largest x with |1 − x + x²/2 − x³/6 + x⁴/24| ≤ 1: RK4's stability limit on the negative real axis."""


@pytest.fixture(autouse=True)
def _mujoco_log_in_tmp(tmp_path, monkeypatch):
    """MuJoCo logs its warnings (attach conflicts, refusals, blow-ups) to ./MUJOCO_LOG.TXT."""
    monkeypatch.chdir(tmp_path)


def _world(robot_xml: str, *, timestep: float | None = None, integrator: str | None = None) -> mujoco.MjSpec:
    """A default MjSpec world (or with the given option) holding two copies of the robot, 1 m apart."""
    world = mujoco.MjSpec()
    if timestep is not None:
        world.option.timestep = timestep
    if integrator is not None:
        world.option.integrator = INTEGRATORS[integrator]
    for prefix, x in (("a_", 0.0), ("b_", 1.0)):
        frame = world.worldbody.add_frame(pos=[x, 0, 0])
        world.attach(mujoco.MjSpec.from_string(robot_xml), prefix=prefix, frame=frame)
    return world


def _file(name: str) -> str:
    return model_path().with_name(name).read_text()


def _run(m: mujoco.MjModel, seconds: float, *, seed: int = 0) -> tuple[mujoco.MjData, dict]:
    """Step ``seconds``; random ctrl in ctrlrange held for 50 ms when the model has servos (the flight
    model's actuators take none: it flies the gait).  Returns the data and MuJoCo's warning counts."""
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    lo, hi = m.actuator_ctrlrange.T
    servos = bool(m.nu) and m.actuator_plugin.max() < 0
    hold = max(1, int(round(0.05 / m.opt.timestep)))
    for i in range(int(round(seconds / m.opt.timestep))):
        if servos and i % hold == 0:
            d.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(m, d)
    warned = {mujoco.mjtWarning(i).name: d.warning[i].number for i in range(len(d.warning)) if d.warning[i].number}
    return d, warned


def _refusal(err: Exception) -> re.Match:
    lines = [ln for ln in str(err).splitlines() if "aerobat." in ln]
    assert lines, str(err)
    match = REFUSAL.match(lines[0])
    assert match, lines[0]
    return match


def _spin_damping_per_airspeed() -> tuple[float, float]:
    """(k, I) of the rule from the Python reference, independently of the plugin: k = −∂τ_r/∂ω / U,
    the air's damping of the plate's spin about its span axis per unit airspeed (N·m·s/rad per m/s),
    at the worst angle of attack (a 0.5° grid), by central differences of ``aero.wing_wrench``; I the wing's inertia
    about that axis (kg·m², its CoM lies on it)."""
    U, dw = 3.0, 1e-4
    best = 0.0
    grid = np.arange(-179.5, 180.0, 0.5)
    for alpha in np.deg2rad(grid[grid != 0.0]):  # ±90° included; b = 0 skipped (the lift flips there)
        v = U * np.array([np.cos(alpha), -np.sin(alpha), 0.0])  # left wing: e_n = −y, so b = U·sin α
        tau = [aero.wing_wrench(np.eye(3), np.zeros(3), v, np.array([0.0, 0.0, w]), "left", wind=np.zeros(3))[1][2]
               for w in (dw, -dw)]
        best = max(best, -(tau[0] - tau[1]) / (2 * dw) / U)
    m = load_aero_model()
    b = m.body("wing_left").id
    assert np.array_equal(m.body_iquat[b], [1, 0, 0, 0]) and not m.body_ipos[b][:2].any()
    return best, float(m.body_inertia[b][2])


def _floor3(x: float) -> float:
    unit = 10.0 ** (np.floor(np.log10(x)) - 2)
    return float(np.floor(x / unit) * unit)


def test_the_plain_robots_are_stable_for_ten_seconds_in_a_default_world():
    m = _world(_file("aerobat.xml")).compile()
    assert m.opt.timestep == 0.002 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    d, warned = _run(m, 10.0)
    assert not warned, warned
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()


@pytest.mark.parametrize("name", FILES[1:])
@pytest.mark.parametrize("integrator", ["Euler", "RK4", "implicitfast"])
def test_the_air_robots_are_refused_by_a_two_millisecond_world(name, integrator):
    """MuJoCo's default world (Euler), and RK4 or implicitfast at its 2-ms step: refused when the
    world compiles, by the air plugin, with the world's step and integrator and the steps the rule
    admits for the file's airspeed."""
    world = _world(_file(name), integrator=None if integrator == "Euler" else integrator)
    with pytest.raises(ValueError) as err:
        world.compile()
    match = _refusal(err.value)
    assert float(match[1]) == 0.002 and match[2] == integrator
    assert float(match[4]) == native.FILE_AIRSPEED[name]
    k, inertia = _spin_damping_per_airspeed()
    limit = RK4_LIMIT if integrator == "RK4" else 2.0
    airspeed = native.FILE_AIRSPEED[name]
    for printed, exact in ((match[3], limit * inertia / (k * 0.002)), (match[5], 2.0 * inertia / (k * airspeed)),
                           (match[6], RK4_LIMIT * inertia / (k * airspeed))):
        # printed rounded down to 3 digits (a bound stays a bound); k from the reference to ~1e-8
        assert float(printed) == pytest.approx(_floor3(exact), rel=1e-12) or \
            float(printed) == pytest.approx(exact, rel=1e-2), (printed, exact)
        assert float(printed) <= exact * (1 + 1e-6)


def test_the_spin_damping_is_twice_the_drag_at_ninety_degrees():
    """The rule's K: the quasi-steady normal force at α = ±90° is −q·C_D(90°)·|b|·b, whose slope
    −∂f_b/∂b = 2·C_D(90°)·|b| is the largest over α; so k = (chord/4)²·ρ/2·chord·span·2·C_D(90°)."""
    k, inertia = _spin_damping_per_airspeed()
    cd90 = 1.92 - 1.55 * np.cos(np.deg2rad(2.04 * 90.0 - 9.82))
    c, s, rho = PAPER.wing_chord, PAPER.wing_span, PAPER.air_density
    assert k == pytest.approx((c / 4) ** 2 * 0.5 * rho * c * s * 2 * cd90, rel=1e-6)
    assert inertia == 2.11e-7


def test_the_refusal_is_made_where_mujoco_runs_init(capfd):
    """A file compiled at its own options is admitted; the same model with MuJoCo's default options
    set afterwards is refused when the MjData is made (MuJoCo raises its generic error; the plugin's
    line goes to the warning output)."""
    m = mujoco.MjModel.from_xml_path(str(model_path(aero=True)))
    mujoco.MjData(m)
    m.opt.timestep, m.opt.integrator = 0.002, INTEGRATORS["Euler"]
    with pytest.raises(mujoco.FatalError, match="plugin->init failed"):
        mujoco.MjData(m)
    lines = [ln.removeprefix("WARNING: ") for ln in capfd.readouterr().err.splitlines() if "aerobat.strip_aero" in ln]
    match = REFUSAL.match(lines[-1])
    assert match and float(match[1]) == 0.002 and match[2] == "Euler"


@pytest.mark.parametrize("name, integrator", [("aerobat_aero.xml", "Euler"), ("aerobat_flight.xml", "RK4")])
def test_at_the_largest_step_the_rule_admits_the_attached_robots_are_stable(name, integrator):
    """The step the refusal names is enough: two robots attached into a world at that step run 10 s
    with no MuJoCo warning (aero: random ctrl; flight: the gait).  The rule is sufficient, not tight
    (it takes the worst angle of attack and the file's airspeed at once): the aero robots also ran
    10 s at 0.5 ms implicitfast and first failed at 0.7 ms."""
    with pytest.raises(ValueError) as err:
        _world(_file(name), integrator=integrator).compile()
    match = _refusal(err.value)
    h = float(match[5] if integrator != "RK4" else match[6])
    m = _world(_file(name), timestep=h, integrator=integrator).compile()
    d, warned = _run(m, 10.0, seed=1)
    assert not warned, warned
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()


@pytest.mark.parametrize("xml", [aero_model_xml, flight_model_xml], ids=["aero", "flight"])
def test_without_the_check_the_default_world_blows_up(xml):
    """What the refusal prevents: aerobat_mj's own variants (timestep_check="off") attached into the
    default world diverge within a second (measured: aero 0.52 s, flight 0.45 s)."""
    m = _world(xml()).compile()
    _, warned = _run(m, 2.0)
    assert "mjWARN_BADQACC" in warned


@pytest.mark.filterwarnings("ignore:timestep .* beyond the largest validated", "ignore:.*no validated timestep")
def test_the_rule_admits_every_step_aerobat_mj_sets_on_its_own_variants():
    """The package's variants (check off) run at the steps it chooses, validated or not (the
    native engine's exact RK4 and servo-law implicitfast variants, the Python loop's air model on
    Euler), and the committed files at their own options."""
    for kw in ({"timestep": 2e-4}, {"timestep": 1e-3}, {"timestep": 5e-3, "allow_unvalidated_timestep": True},
               {"constraint": "pd", "timestep": 1e-4}, {"constraint": "pd", "integrator": "implicit"}):
        tr = simulate(None, 0.01, **kw)
        assert tr.meta["aero_backend"] == "plugin" and np.isfinite(tr.qpos).all(), kw
    tr = simulate(None, 0.02, backend="python", aero_backend="plugin", integrator="euler", timestep=1e-3,
                  allow_unvalidated_timestep=True)
    assert tr.meta["aero_backend"] == "plugin" and tr.meta["constraint_backend"] == "python"
    for name in FILES:
        mujoco.MjData(mujoco.MjModel.from_xml_path(str(model_path().with_name(name))))
