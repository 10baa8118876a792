"""Chamfer distance: hand-computed values, symmetry, invariances, pruning, the CLI."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import instances, run_cli
from shapenetcoco.geometry.chamfer import PointsError, chamfer, chamfer_dense, prune
from shapenetcoco.dataset.points import points_from


def test_hand_computed():
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[0.0, 0, 0], [0, 2, 0], [3, 0, 0]])
    # a->b: 0, min(1, 5, 4)=1 -> mean 0.5 ; b->a: 0, min(4, 5)=4, min(9, 4)=4 -> mean 8/3
    assert chamfer(a, b) == pytest.approx(0.5 + 8 / 3)
    assert chamfer_dense(a, b) == pytest.approx(0.5 + 8 / 3)


def test_symmetric_zero_and_order_invariant():
    rng = np.random.default_rng(0)
    a, b = rng.random((500, 3)), rng.random((700, 3))
    assert chamfer(a, b) == pytest.approx(chamfer(b, a), abs=1e-15)
    assert chamfer(a, a) == 0.0
    assert chamfer(a[rng.permutation(500)], b[rng.permutation(700)]) == pytest.approx(chamfer(a, b), abs=1e-15)
    assert abs(chamfer(a, b) - chamfer_dense(a, b)) < 1e-9


def test_pruning_is_seeded():
    points = np.random.default_rng(1).random((20000, 3))
    one, two, other = prune(points, 8000, 3), prune(points, 8000, 3), prune(points, 8000, 4)
    assert len(one) == 8000 and np.array_equal(one, two) and not np.array_equal(one, other)
    assert len(np.unique(one, axis=0)) == 8000
    assert prune(points[:10], 8000, 0).shape == (10, 3)


def test_bad_points():
    with pytest.raises(PointsError):
        chamfer(np.zeros((0, 3)), np.zeros((3, 3)))
    with pytest.raises(PointsError):
        chamfer(np.array([[np.nan, 0, 0]]), np.zeros((3, 3)))


def test_cli_on_dataset(procedural_dataset, tmp_path):
    record = instances(procedural_dataset)[0]
    folder = procedural_dataset / record["split"] / record["synset"] / record["model_id"]
    same = run_cli("chamfer", folder, folder, check=0)
    assert same.stdout.startswith("chamfer 0 ")
    points = points_from(folder)
    np.save(tmp_path / "shifted.npy", points[::7] + [0.1, 0, 0])
    shifted = run_cli("chamfer", folder, tmp_path / "shifted.npy", check=0)
    expect = chamfer_dense(points, points[::7] + [0.1, 0, 0])
    assert float(shifted.stdout.split()[1]) == pytest.approx(expect, rel=1e-6)
    assert float(shifted.stdout.split()[3]) == pytest.approx(100 * expect, rel=1e-5)
    view = run_cli("chamfer", folder / "frame_00000000_NOXRayTL_00.png", folder / "frame_00000000_Layers.exr",
                   "--max-points", "100", check=0)
    n_png = min(100, len(points_from(folder / "frame_00000000_NOXRayTL_00.png")))
    assert f"({n_png} vs 100 points)" in view.stdout
    missing = run_cli("chamfer", tmp_path / "nothing.ply", folder)
    assert missing.returncode == 2 and "does not exist" in missing.stderr
