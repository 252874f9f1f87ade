"""Trajectory files: a lossless round trip, and one-line errors naming the file and field for bad ones.

Error model: ``save``/``load`` store float64 arrays in an ``.npz`` without any
arithmetic, so the round trip is exact (tolerance 0).
"""

from __future__ import annotations

import json
from dataclasses import fields

import numpy as np
import pytest

from aerobat_mj.gait import FlappingGait
from aerobat_mj.sim import simulate
from aerobat_mj.trajectory import _FIELD_SHAPES, Trajectory

N = 7


def synthetic(rng: np.random.Generator, n: int = N) -> Trajectory:
    """A Trajectory of random numbers with every array at its documented shape."""
    kw = {name: rng.standard_normal((n, *tail)) for name, tail in _FIELD_SHAPES.items()}
    kw["time"] = np.cumsum(rng.uniform(1e-4, 3e-4, n)) - 1e-4
    return Trajectory(meta={"timestep": 2e-4, "constraint": "exact", "note": "ünïcode"}, **kw)


def _rewrite(path, **changes) -> None:
    """Rewrite a saved trajectory file with some arrays replaced (None: removed)."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def test_the_validator_covers_every_field():
    assert set(_FIELD_SHAPES) == {f.name for f in fields(Trajectory)} - {"meta"}


def test_round_trip_is_exact(tmp_path, rng):
    tr = synthetic(rng)
    p = tr.save(tmp_path / "run.npz")
    back = Trajectory.load(p)
    for name in _FIELD_SHAPES:
        # bit-identical: .npz stores the float64 bytes, no conversion happens either way
        np.testing.assert_array_equal(getattr(back, name), getattr(tr, name))
        assert getattr(back, name).dtype == np.float64
    assert back.meta == tr.meta
    assert sorted(x.name for x in tmp_path.iterdir()) == ["run.npz"]  # no temporary left


def test_a_simulated_run_passes_the_checks(tmp_path):
    """The shapes the validator demands are the ones simulate() produces."""
    tr = simulate(FlappingGait.paper(), 0.002)
    back = Trajectory.load(tr.save(tmp_path / "sim.npz"))
    np.testing.assert_array_equal(back.qpos, tr.qpos)  # bit-identical: binary float64 round trip
    assert len(back) == 11  # 0.002 s in 0.2-ms steps, plus t = 0


def test_save_refuses_another_suffix(tmp_path, rng):
    tr = synthetic(rng)
    for name in ("a.txt", "a"):
        with pytest.raises(ValueError, match=r"\.npz"):
            tr.save(tmp_path / name)
    assert list(tmp_path.iterdir()) == []  # nothing written, nothing renamed silently
    with pytest.raises(FileNotFoundError, match="does not exist"):
        tr.save(tmp_path / "missing" / "a.npz")


def _assert_one_line(err: pytest.ExceptionInfo, path, *words: str) -> None:
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg, msg
    for w in words:
        assert w in msg, msg


def test_truncated_and_foreign_files(tmp_path, rng):
    good = synthetic(rng).save(tmp_path / "good.npz")
    data = good.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError) as e:
        Trajectory.load(cut)
    _assert_one_line(e, cut, "not an aerobat trajectory")

    npy = tmp_path / "renamed.npz"
    with open(npy, "wb") as fh:
        np.save(fh, np.zeros((N, 15)))
    with pytest.raises(ValueError) as e:
        Trajectory.load(npy)
    _assert_one_line(e, npy, "single ndarray")

    pickled = tmp_path / "pickled.npz"
    with open(pickled, "wb") as fh:
        np.savez(fh, time=np.array([object()], dtype=object))
    with pytest.raises(ValueError) as e:
        Trajectory.load(pickled)
    _assert_one_line(e, pickled)

    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(ValueError) as e:
        Trajectory.load(text)
    _assert_one_line(e, text, "not an aerobat trajectory")

    with pytest.raises(ValueError) as e:
        Trajectory.load(tmp_path)
    _assert_one_line(e, tmp_path, "directory")
    with pytest.raises(FileNotFoundError):
        Trajectory.load(tmp_path / "nope.npz")


@pytest.mark.parametrize(("field", "value", "words"), [
    ("qpos", None, ["lacks", "qpos"]),
    ("meta", None, ["lacks", "meta"]),
    ("qpos", np.zeros((N, 7)), ["'qpos'", "(7, 7)", "(N, 15)"]),
    ("aero_force", np.zeros((N, 3)), ["'aero_force'", "(N, 2, 3)"]),
    ("time", np.zeros((N, 1)), ["'time'", "(N,)"]),
    ("torque", np.zeros((N - 1, 8)), ["'torque'", f"{N - 1} samples", f"'time' has {N}"]),
    ("joints", np.zeros((N, 8), dtype=np.int64), ["'joints'", "int64"]),
    ("euler", np.full((N, 3), "x"), ["'euler'", "dtype"]),
    ("time", np.zeros(N), ["'time'", "increasing"]),
    ("time", np.zeros(0), ["'time'"]),
    ("meta", np.array("{not json"), ["'meta'", "not JSON"]),
    ("meta", np.array(json.dumps([1, 2])), ["'meta'", "object"]),
    ("meta", np.zeros(3), ["'meta'"]),
])
def test_each_bad_field_is_named(tmp_path, rng, field, value, words):
    p = synthetic(rng).save(tmp_path / "run.npz")
    _rewrite(p, **{field: value})
    with pytest.raises(ValueError) as e:
        Trajectory.load(p)
    _assert_one_line(e, p, *words)
