"""Pose metrics: ADD, ADD-S, ADD(-S), AUC and the per-object table."""
import numpy as np
import pytest
import roma
import torch
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rede import metrics


@pytest.fixture(scope="module")
def cylinder():
    """A can-like cylinder (radius 4 cm, height 10 cm, axis z): 800 surface points."""
    mesh = trimesh.creation.cylinder(radius=0.04, height=0.10, sections=64)
    return trimesh.sample.sample_surface_even(mesh, 800, seed=0)[0]


def _pose(seed):
    R = Rotation.random(random_state=seed).as_matrix()
    t = np.random.default_rng(seed).normal(0, 0.1, 3) + [0, 0, 0.7]
    return R, t


def test_gt_pose_scores_zero(cylinder):
    R, t = _pose(0)
    assert metrics.add(R, t, R, t, cylinder) == 0.0
    assert metrics.adds(R, t, R, t, cylinder) == 0.0
    Rb = torch.as_tensor(np.stack([R, R]))
    tb = torch.as_tensor(np.stack([t, t]))
    assert torch.equal(metrics.add(Rb, tb, Rb, tb, torch.as_tensor(cylinder)),
                       torch.zeros(2, dtype=torch.float64))


def test_add_of_a_translation_is_its_length(cylinder):
    R, t = _pose(1)
    shift = np.array([0.003, -0.004, 0.0])           # 5 mm
    assert metrics.add(R, t + shift, R, t, cylinder) == pytest.approx(0.005, abs=1e-12)
    assert metrics.translation_error(t + shift, t) == pytest.approx(0.005, abs=1e-12)


def test_adds_matches_kdtree_reference(cylinder):
    R, t = _pose(2)
    R_gt, t_gt = _pose(3)
    want = cKDTree(cylinder @ R.T + t).query(cylinder @ R_gt.T + t_gt)[0].mean()
    assert metrics.adds(R, t, R_gt, t_gt, cylinder) == pytest.approx(want, rel=1e-9)


def test_symmetric_object_rotated_about_its_axis(cylinder):
    R_gt, t_gt = _pose(4)
    adds_vals, add_vals = [], []
    for deg in (10, 45, 90, 180):
        R = R_gt @ Rotation.from_euler("z", deg, degrees=True).as_matrix()
        add_vals.append(metrics.add(R, t_gt, R_gt, t_gt, cylinder))
        adds_vals.append(metrics.adds(R, t_gt, R_gt, t_gt, cylinder))
        assert metrics.add_or_adds(R, t_gt, R_gt, t_gt, cylinder, True) == adds_vals[-1]
        assert metrics.add_or_adds(R, t_gt, R_gt, t_gt, cylinder, False) == add_vals[-1]
        assert metrics.rotation_error_deg(R, R_gt) == pytest.approx(deg, abs=1e-6)
    assert max(adds_vals) < 0.004                     # ~ the point spacing
    assert np.all(np.diff(add_vals) > 0) and add_vals[-1] > 0.04
    # batched, mixed symmetric flags, torch in -> torch out
    Rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    Rs = torch.as_tensor(np.stack([R_gt @ Rz] * 2))
    tb = torch.as_tensor(np.stack([t_gt] * 2))
    Rg = torch.as_tensor(np.stack([R_gt] * 2))
    both = metrics.add_or_adds(Rs, tb, Rg, tb, torch.as_tensor(cylinder), [True, False])
    assert isinstance(both, torch.Tensor) and both[0] < 0.004 and both[1] > 0.04


def test_auc_extremes_and_hand_computed_example():
    assert metrics.auc(np.zeros(7)) == pytest.approx(100.0)
    assert metrics.auc(np.full(5, 0.2)) == 0.0
    assert metrics.auc([0.10001, 0.5]) == 0.0
    # [0.01, 0.03, 0.2]: accuracy 1/3 from 1 cm, 2/3 from 3 cm to 10 cm (toolbox right sums)
    want = (0.01 * 1 / 3 + 0.02 * 2 / 3 + 0.07 * 2 / 3) / 0.1 * 100
    assert metrics.auc([0.03, 0.2, 0.01]) == pytest.approx(want)
    assert metrics.auc([0.03, np.nan, 0.01]) == pytest.approx(want)   # NaN = failure
    # a custom threshold rescales: distances in [0, 0.02] with max 0.02 as with 0.1 and x5
    d = np.random.default_rng(0).uniform(0, 0.1, 50)
    assert metrics.auc(d / 5, max_threshold=0.02) == pytest.approx(metrics.auc(d))
    # dense uniform distances on [0, 10 cm]: the area under y = x / 0.1 is 50 %
    assert metrics.auc(np.linspace(0, 0.1, 10001)) == pytest.approx(50.0, abs=0.02)


def test_accuracy_below_thresholds():
    d = np.array([0.005, 0.019, 0.02, 0.05])
    assert metrics.accuracy_below(d, 0.02) == 50.0
    assert metrics.accuracy_below_diameter(d, [0.1, 0.2, 0.3, 0.4], frac=0.1) == 75.0
    assert metrics.accuracy_below_diameter(torch.as_tensor(d), 0.15) == 25.0


def test_per_object_table_and_format():
    rng = np.random.default_rng(1)
    recs = []
    for obj, sym, diam in ((1, False, 0.2), (13, True, 0.1)):
        for _ in range(20):
            adds = rng.uniform(0, 0.05)
            recs.append(dict(obj_id=obj, adds=adds, add=adds + rng.uniform(0, 0.05),
                             diameter=diam, symmetric=sym))
    table = metrics.per_object_table(recs)
    assert [r.obj_id for r in table.rows] == [1, 13] and table.mean.count == 40
    for row in table.rows:
        mine = [r for r in recs if r["obj_id"] == row.obj_id]
        s = [r["adds"] for r in mine]
        a_s = [r["adds"] if r["symmetric"] else r["add"] for r in mine]
        assert row.count == 20
        assert row.adds_auc == pytest.approx(metrics.auc(s))
        assert row.add_s_auc == pytest.approx(metrics.auc(a_s))
        assert row.adds_below_2cm == pytest.approx(metrics.accuracy_below(s, 0.02))
        assert row.add_s_below_01d == pytest.approx(
            metrics.accuracy_below_diameter(a_s, mine[0]["diameter"]))
    assert table.rows[1].add_s_auc == table.rows[1].adds_auc            # symmetric object
    assert table.rows[0].add_s_auc < table.rows[0].adds_auc
    assert table.mean.adds_auc == pytest.approx(np.mean([r.adds_auc for r in table.rows]))
    assert table.pooled.adds_auc == pytest.approx(metrics.auc([r["adds"] for r in recs]))
    text = metrics.format_table(table, names={1: "002_master_chef_can"})
    lines = text.splitlines()
    assert "002_master_chef_can" in lines[2] and lines[3].lstrip().startswith("13")
    assert len({len(line) for line in lines}) == 1                      # fixed width
    assert f"{table.mean.adds_auc:.2f}" in lines[-2]


def test_rotation_error_batched_torch():
    R = roma.random_rotmat(4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    Rz = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, np.deg2rad(30.0)], dtype=torch.float64))
    err = metrics.rotation_error_deg(R @ Rz, R)
    assert isinstance(err, torch.Tensor) and torch.allclose(err, torch.full((4,), 30.0,
                                                                            dtype=torch.float64))
