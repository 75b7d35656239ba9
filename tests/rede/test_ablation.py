"""rede eval --ablation: the five-row table for ground-truth and noisy masks, JSON, plot."""
import json

import numpy as np
import pytest

from rede.ablation import VARIANTS, ablation
from rede.cli import main
from rede.evaluate import evaluate
from rede.refiner import RefinerConfig
from rede.train_refiner import RefinerTrainConfig, train_refiner
from tests.fixtures import rede as fixtures_rede

SPLIT = fixtures_rede.SPLIT
N = 8
KEYS = ("adds_auc", "add_s_auc", "adds_below_2cm")


@pytest.fixture(scope="module")
def ckpts(root, tmp_path_factory):
    """(estimator best.pt, refined.pt) of tiny runs."""
    run = tmp_path_factory.mktemp("run")
    fixtures_rede.train_tiny(root, run, epochs=5, pose_loss_start_epoch=3, val_fraction=0.34)
    cfg = RefinerTrainConfig(epochs=1, batch_size=4, lr=2e-3, num_workers=0, device="cpu",
                             refiner=RefinerConfig(point_dims=(32, 64), fusion_dim=64,
                                                   global_dim=128, head_dims=(64, 32)))
    out = tmp_path_factory.mktemp("refined")
    train_refiner(cfg, run / "best.pt", root, SPLIT, out, progress=False)
    return run / "best.pt", out / "refined.pt"


def test_ablation_command_prints_both_tables_and_writes_json(root, ckpts, tmp_path, capsys):
    refined = ckpts[1]
    report_path, plots = tmp_path / "ablation.json", tmp_path / "plots"
    rc = main(["eval", "--ablation", "--data", str(root), "--split", SPLIT, "--ckpt",
               str(refined), "--json", str(report_path), "--plots", str(plots),
               "--max-samples", str(N), "--workers", "0", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    gt, noisy = text.split("Ablation, noisy masks")
    assert gt.startswith("Ablation, ground-truth masks")
    for part in (gt, noisy):
        for v in VARIANTS:
            assert v.label in part and v.short in part
        assert "ADD-S AUC" in part and "ADD(-S) AUC" in part and "ADD-S < 2 cm" in part
        assert "no refiner" not in part
    report = json.loads(report_path.read_text(), parse_constant=lambda c: pytest.fail(c))
    assert report["settings"]["has_refiner"] and report["settings"]["masks"] == ["gt", "noisy"]
    assert [v["key"] for v in report["variants"]] == [v.key for v in VARIANTS]
    for mask in ("gt", "noisy"):
        rows = report["tables"][mask]
        assert set(rows) == {v.key for v in VARIANTS}
        for key, row in rows.items():
            assert row["n_samples"] == N and [o["obj_id"] for o in row["objects"]] == [1, 2]
            for k in KEYS:
                assert 0 <= row["mean"][k] <= 100
                assert row["mean"][k] == pytest.approx(np.mean([o[k] for o in row["objects"]]))
            assert row["samples"]["obj_id"] == rows["svd"]["samples"]["obj_id"]  # same samples
        assert rows["icp"]["stages"] == ["doe", "refiner", "icp"]
        assert rows["svd"]["settings"]["doe_keypoints"] is False
        # every stage changes the poses
        adds = {k: np.array(r["samples"]["adds"]) for k, r in rows.items()}
        keys = [v.key for v in VARIANTS]
        for a, b in zip(keys[:-1], keys[1:]):
            assert not np.allclose(adds[a], adds[b]), (mask, a, b)
    # the rows are plain evaluations of the checkpoint
    direct = evaluate(refined, root, SPLIT, mask="noisy", max_samples=N)
    assert report["tables"]["noisy"]["refiner"]["mean"] == pytest.approx(direct["mean"])
    plain = evaluate(refined, root, SPLIT, refine=False, max_samples=N)
    assert report["tables"]["gt"]["doe"]["mean"] == pytest.approx(plain["mean"])
    assert report["tables"]["gt"]["doe"]["samples"]["adds"] != \
        report["tables"]["noisy"]["doe"]["samples"]["adds"]
    data = (plots / "ablation.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_checkpoint_without_refiner(root, ckpts):
    best = ckpts[0]
    rep = ablation(best, root, SPLIT, ("gt",), max_samples=N)
    rows = rep["tables"]["gt"]
    assert list(rep["tables"]) == ["gt"] and rows["refiner"] is None
    assert rows["icp"]["stages"] == ["doe", "icp"]
    assert "(checkpoint has no refiner)" in rep["text"] and "+ ICP (no refiner)" in rep["text"]
    icp = evaluate(best, root, SPLIT, icp=True, max_samples=N)
    assert rows["icp"]["mean"] == pytest.approx(icp["mean"])


def test_ablation_rejects_single_run_flags(root, ckpts, capsys):
    rc = main(["eval", "--ablation", "--data", str(root), "--split", SPLIT, "--ckpt",
               str(ckpts[1]), "--icp", "--estimator", "svd", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "--icp" in err and "--estimator" in err and err.count("\n") == 1
