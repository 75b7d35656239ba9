"""Training loop, resuming, scene-wise validation split and checkpoints (tiny CPU runs)."""
import argparse
import csv
import dataclasses

import numpy as np
import pytest
import torch

from rede.checkpoint import (
    CheckpointError,
    inference_copy,
    load_checkpoint,
    object_table_from_dict,
    object_table_to_dict,
    save_checkpoint,
)
from rede.cli import main
from rede.core.config import ConfigError, build_config
from rede.data import BOPFrameSource
from rede.evaluate import evaluate
from rede.keypoints import load_object_table
from rede.network import NetworkConfig, REDENet
from rede.train import (
    SceneSubset,
    TrainConfig,
    build_datasets,
    learning_rate,
    oversample_weights,
    split_scenes,
    train,
)
from tests import REPO
from tests.fixtures import rede as fixtures_rede


@pytest.fixture(scope="module")
def trained(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    result = fixtures_rede.train_tiny(root, out, val_fraction=0.34)
    return out, result


# --------------------------------------------------------------------------- training
def test_loss_decreases_and_adds_accuracy_rises(root, trained, tmp_path):
    out, result = trained
    hist = result["history"]
    assert len(hist) == 8 and [h["epoch"] for h in hist] == list(range(8))
    # offsets only for epochs 0-3, then the DOE pose loss joins
    assert all(h["pose"] == 0 for h in hist[:4]) and all(h["pose"] > 0 for h in hist[4:])
    assert hist[3]["offset"] < 0.5 * hist[0]["offset"]
    assert hist[-1]["offset"] < 0.5 * hist[0]["offset"]
    assert hist[-1]["pose"] < hist[4]["pose"]
    trained_rep = evaluate(out / "last.pt", root, fixtures_rede.SPLIT)
    untrained = fixtures_rede.untrained_checkpoint(root, tmp_path / "untrained.pt")
    untrained_rep = evaluate(untrained, root, fixtures_rede.SPLIT)
    t, u = trained_rep["mean"], untrained_rep["mean"]
    assert t["count"] == u["count"] > 10
    assert t["adds_below_2cm"] >= u["adds_below_2cm"] + 30
    assert t["adds_auc"] > u["adds_auc"] + 3
    assert t["add_s_auc"] > u["add_s_auc"] + 3


def test_run_folder_log_and_best_checkpoint(trained):
    out, result = trained
    assert (out / "config.yaml").is_file() and result["last"] == out / "last.pt"
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert result["best"] == out / "best.pt" and result["best"].is_file()
    with open(out / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    epochs = [r for r in rows if r["kind"] == "epoch"]
    assert [int(r["epoch"]) for r in epochs] == list(range(8))
    assert any(r["kind"] == "step" for r in rows)
    val = [float(r["val_add_s_auc"]) for r in epochs]
    assert all(0 <= v <= 100 for v in val) and int(epochs[0]["val_count"]) > 0
    # the learning diagnostics: keypoints, floor, rotation (the box is not symmetric)
    for r in epochs:
        assert 0 < float(r["val_kp_err_mm"]) < 500 and 0 < float(r["val_kp_spread_ratio"]) < 5
        assert 0 <= float(r["val_rot_median_deg"]) <= float(r["val_rot_p90_deg"]) <= 180
        assert 0 <= float(r["val_floor_add_s_auc"]) <= 100
    # the trained keypoints are closer to the truth than the first epoch's
    assert float(epochs[-1]["val_kp_err_mm"]) < float(epochs[0]["val_kp_err_mm"])
    assert result["best_metric"] == pytest.approx(max(val), abs=1e-4)
    best = load_checkpoint(out / "best.pt")
    assert best["optimizer"] is None
    assert best["history"][-1]["val_add_s_auc"] == result["best_metric"]
    last = load_checkpoint(out / "last.pt")
    assert last["epoch"] == 8 and last["step"] == result["step"] > 0
    assert last["config"]["network"]["n_objects"] == 2


def test_the_pose_loss_and_validation_use_the_minimal_bank(root, tmp_path, monkeypatch):
    """Training keeps the paper's 84 minimal fits although inference defaults to a larger
    bank (rede.doe.inference_bank): a run's loss and validation log stay comparable."""
    import rede.doe as doe
    sizes_seen, real = set(), doe.solver_bank

    def spy(model_kps, pred_kps, sizes=doe.MINIMAL_BANK):
        sizes_seen.add(tuple(sizes))
        return real(model_kps, pred_kps, sizes)
    monkeypatch.setattr(doe, "solver_bank", spy)
    cfg = fixtures_rede.tiny_config(epochs=2, pose_loss_start_epoch=1, max_steps_per_epoch=2)
    train(cfg, root, fixtures_rede.SPLIT, tmp_path / "run", progress=False)
    assert sizes_seen == {doe.MINIMAL_BANK}


@pytest.mark.parametrize("field", [None, 16])
def test_distance_field_scores_the_pose_loss_and_validation_from_the_whole_cloud(
        root, tmp_path, monkeypatch, field):
    """``distance_field: N`` reads every DOE residual of training (the pose loss) and of its
    validation from the model clouds' distance fields; without it, k-d-tree queries on
    ``n_residual_model_points`` random model points score them, as before."""
    import rede.doe as doe
    calls = {"field": 0, "tree": []}
    real_field, real_tree = doe.candidate_field_residuals, doe.candidate_residuals

    def spy_field(R, t, scene, residual_field):
        calls["field"] += 1
        assert residual_field[0].shape[-3:] == (field,) * 3
        return real_field(R, t, scene, residual_field)

    def spy_tree(R, t, model, scene, **kwargs):
        calls["tree"].append(model.shape[1])
        return real_tree(R, t, model, scene, **kwargs)
    monkeypatch.setattr(doe, "candidate_field_residuals", spy_field)
    monkeypatch.setattr(doe, "candidate_residuals", spy_tree)
    cfg = fixtures_rede.tiny_config(epochs=1, pose_loss_start_epoch=0, max_steps_per_epoch=2,
                                    distance_field=field, n_residual_model_points=50,
                                    val_fraction=0.5, val_max_samples=4)
    train(cfg, root, fixtures_rede.SPLIT, tmp_path / "run", progress=False)
    state = load_checkpoint(tmp_path / "run" / "last.pt")
    assert state["step"] == 2 and all(np.isfinite(h["pose"]) for h in state["history"])
    # (the validation's pose scores read the whole cloud, 200 points, by k-d tree either way)
    if field is None:
        assert calls["field"] == 0 and calls["tree"].count(50) >= 3   # 2 steps, validation
    else:
        assert calls["field"] >= 3 and 50 not in calls["tree"]


@pytest.mark.parametrize("amp", [False, True])
def test_amp_on_the_cpu_runs_the_network_under_bf16_autocast(root, tmp_path, monkeypatch, amp):
    """``amp: true`` on the CPU autocasts the network's forward to bf16 (and only it: the
    weights, the loss and the checkpoint stay float32); without it nothing is autocast."""
    from rede.network import REDENet
    seen, real = [], REDENet.forward

    def spy(self, *args, **kwargs):
        seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")))
        return real(self, *args, **kwargs)
    monkeypatch.setattr(REDENet, "forward", spy)
    cfg = fixtures_rede.tiny_config(epochs=2, pose_loss_start_epoch=1, max_steps_per_epoch=2,
                                    amp=amp, device="cpu")
    train(cfg, root, fixtures_rede.SPLIT, tmp_path / "run", progress=False)
    state = load_checkpoint(tmp_path / "run" / "last.pt")
    assert state["step"] == 4 and all(np.isfinite(h["loss"]) for h in state["history"])
    training = seen[:2]                      # the first epoch's two steps (then validation)
    if amp:
        assert training == [(True, torch.bfloat16)] * 2
    else:
        assert seen and not any(on for on, _ in seen)
    assert all(v.dtype == torch.float32 for v in state["model"].values() if v.is_floating_point())


@pytest.mark.parametrize("confidence_weight", [0.0, 1.0])
def test_steps_that_read_no_confidence_skip_the_confidence_head(root, tmp_path, monkeypatch,
                                                                confidence_weight):
    """The confidence head runs in the steps whose loss reads it (the pose loss, or the
    confidence loss), and in none of the offset-only steps before the pose loss starts."""
    from rede.network import REDENet
    seen, real = [], REDENet.forward

    def spy(self, *args, **kwargs):
        out = real(self, *args, **kwargs)
        if self.training:
            seen.append(out["conf"] is not None)
        return out
    monkeypatch.setattr(REDENet, "forward", spy)
    cfg = fixtures_rede.tiny_config(epochs=2, pose_loss_start_epoch=1, max_steps_per_epoch=2)
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(
        cfg.loss, confidence_weight=confidence_weight))
    train(cfg, root, fixtures_rede.SPLIT, tmp_path / "run", progress=False)
    assert seen == ([True] * 4 if confidence_weight else [False, False, True, True])


@pytest.mark.parametrize("keep", [True, False])
def test_training_keeps_freed_memory_when_configured(root, tmp_path, monkeypatch, keep):
    """``keep_freed_memory`` (the default) sets the allocator before training; off, the
    process's allocator is left alone."""
    import rede.core.memory as memory
    calls = []
    monkeypatch.setattr(memory, "keep_freed_memory", lambda: calls.append(1) or True)
    cfg = dataclasses.replace(fixtures_rede.tiny_config(epochs=1, max_steps_per_epoch=1),
                              keep_freed_memory=keep)
    train(cfg, root, fixtures_rede.SPLIT, tmp_path / "run", progress=False)
    assert calls == ([1] if keep else [])
    assert TrainConfig().keep_freed_memory


def test_resume_after_interruption_matches_straight_run(root, tmp_path):
    cfg = fixtures_rede.tiny_config(epochs=3, pose_loss_start_epoch=2, max_steps_per_epoch=3)
    train(cfg, root, fixtures_rede.SPLIT, tmp_path / "straight", progress=False)

    def interrupt(epoch, row):
        if epoch == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, root, fixtures_rede.SPLIT, tmp_path / "cut", progress=False,
              on_epoch_end=interrupt)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["epoch"] == 2
    with pytest.raises(Exception, match="--resume"):
        train(cfg, root, fixtures_rede.SPLIT, tmp_path / "cut", progress=False)
    # resume through the CLI: the stored configuration is used
    assert main(["train", "--data", str(root), "--split", fixtures_rede.SPLIT,
                 "--out", str(tmp_path / "cut"), "--resume", "--quiet"]) == 0
    a = load_checkpoint(tmp_path / "straight" / "last.pt")
    b = load_checkpoint(tmp_path / "cut" / "last.pt")
    assert a["epoch"] == b["epoch"] == 3 and a["step"] == b["step"]
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-5, atol=1e-6)
    for ha, hb in zip(a["history"], b["history"]):
        assert ha["loss"] == pytest.approx(hb["loss"], rel=1e-5)
    with open(tmp_path / "cut" / "log.csv", newline="") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f) if r["kind"] == "epoch"] == [0, 1, 2]


def test_resume_rejects_a_changed_config(root, tmp_path):
    cfg = fixtures_rede.tiny_config(epochs=1, max_steps_per_epoch=1)
    train(cfg, root, fixtures_rede.SPLIT, tmp_path, progress=False)
    with pytest.raises(ConfigError, match="lr"):
        train(dataclasses.replace(cfg, epochs=2, lr=1e-2), root, fixtures_rede.SPLIT, tmp_path,
              progress=False, resume=True)


def test_validation_holds_out_whole_scenes(root):
    train_ids, val_ids = split_scenes([0, 1, 2, 5], 0.3, seed=0)
    assert len(val_ids) == 1 and sorted(train_ids + val_ids) == [0, 1, 2, 5]
    assert split_scenes([0, 1, 2, 5], 0.3, seed=0) == (train_ids, val_ids)
    assert split_scenes([0, 1], 0.0, seed=0) == ([0, 1], [])
    with pytest.raises(ConfigError, match="2 scenes"):
        split_scenes([3], 0.5, seed=0)
    source = BOPFrameSource(root, fixtures_rede.SPLIT)
    a, b = SceneSubset(source, [0, 2]), SceneSubset(source, [1])
    assert len(a) + len(b) == len(source)
    assert set(a.refs[:, 0]) == {0, 2} and set(b.refs[:, 0]) == {1}
    assert b.load(0).frame[0] == 1 and b.obj_id(0) == int(b.refs[0, 3])


def test_learning_rate_schedules():
    cfg = TrainConfig(epochs=11, lr=1e-3, lr_min=1e-5)
    assert learning_rate(cfg, 0) == pytest.approx(1e-3)
    assert learning_rate(cfg, 10) == pytest.approx(1e-5)
    assert learning_rate(cfg, 5) == pytest.approx((1e-3 + 1e-5) / 2)
    step = dataclasses.replace(cfg, lr_schedule="step", lr_step_epochs=4, lr_gamma=0.5)
    assert [learning_rate(step, e) for e in (0, 3, 4, 8)] == pytest.approx(
        [1e-3, 1e-3, 5e-4, 2.5e-4])
    with pytest.raises(ConfigError):
        TrainConfig(lr_schedule="linear")


def test_yaml_preset_loads_with_nested_sections():
    cfg = build_config(TrainConfig, None, REPO / "configs" / "rede_light.yaml")
    assert cfg.network.preset == "light" and cfg.data.num_points == 256
    assert cfg.loss.beta == pytest.approx(0.1) and cfg.batch_size == 16 and cfg.num_workers == 2


# --------------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def saved(root, tmp_path_factory):
    objects = load_object_table(root, n_model_points=50)
    torch.manual_seed(0)
    model = REDENet(NetworkConfig(n_objects=len(objects), cnn_widths=(8, 8, 8, 8),
                                  point_dims=(8, 8), fusion_dim=8, global_dim=8, head_dims=(8,)))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    out = model(torch.randn(2, 3, 16, 16), torch.randn(2, 5, 3), torch.randint(0, 256, (2, 5)),
                torch.zeros(2, dtype=torch.long))
    out["offsets"].square().sum().backward()
    opt.step()
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    save_checkpoint(path, model, opt, 4, {"lr": 1e-3, "nested": {"sizes": (1, 2)}}, objects,
                    {"note": "x"}, step=17, history=[{"epoch": 0, "loss": 1.5}])
    return path, model, opt, objects


def test_checkpoint_round_trip(saved):
    path, model, opt, objects = saved
    state = load_checkpoint(path)
    assert state["epoch"] == 4 and state["step"] == 17 and state["extra"] == {"note": "x"}
    assert state["config"] == {"lr": 1e-3, "nested": {"sizes": [1, 2]}}
    assert state["history"] == [{"epoch": 0, "loss": 1.5}]
    for k, v in model.state_dict().items():
        assert torch.equal(state["model"][k], v)
    torch.load(path, weights_only=True)          # plain content only
    opt2 = torch.optim.Adam(model.parameters(), lr=1e-3)
    opt2.load_state_dict(state["optimizer"])
    a, b = opt.state_dict()["state"][0], opt2.state_dict()["state"][0]
    assert torch.equal(a["exp_avg"], b["exp_avg"])
    table = object_table_from_dict(state["objects"])
    assert table.obj_ids == objects.obj_ids
    for i in objects:
        o, r = objects[i], table[i]
        np.testing.assert_array_equal(o.model_points, r.model_points)
        np.testing.assert_array_equal(o.keypoints, r.keypoints)
        assert (o.diameter, o.symmetric) == (r.diameter, r.symmetric)
        assert o.sym_continuous == r.sym_continuous
        np.testing.assert_array_equal(o.sym_discrete, r.sym_discrete)
    assert object_table_to_dict(table)[2]["sym_continuous"] == [[[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]]
    assert not list(path.parent.glob(".*tmp"))   # no temporary file left behind


def test_inference_copy_drops_the_optimiser_and_keeps_the_rest(saved, tmp_path):
    path, model, _, objects = saved
    copy = inference_copy(path, tmp_path / "shipped.pt")
    state, orig = load_checkpoint(copy), load_checkpoint(path)
    assert orig["optimizer"] is not None and state["optimizer"] is None
    assert copy.stat().st_size < path.stat().st_size
    for k in ("epoch", "step", "history", "config", "network", "extra"):
        assert state[k] == orig[k], k
    for k, v in model.state_dict().items():
        assert torch.equal(state["model"][k], v)
    assert object_table_from_dict(state["objects"]).obj_ids == objects.obj_ids
    with pytest.raises(CheckpointError, match="missing.pt"):
        inference_copy(tmp_path / "missing.pt", tmp_path / "out.pt")
    assert not (tmp_path / "out.pt").exists()


def test_checkpoint_errors_name_the_file(saved, tmp_path):
    path = saved[0]
    raw = path.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(raw[: len(raw) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    pickled = tmp_path / "pickled.pt"
    torch.save({"format": "rede-checkpoint", "obj": argparse.Namespace(a=1)},
               pickled)
    for bad in (truncated, garbage, other, pickled, tmp_path / "missing.pt", tmp_path):
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(bad)
        msg = str(e.value)
        assert str(bad) in msg and "\n" not in msg


def test_save_rejects_unstorable_values(saved, tmp_path):
    _, model, _, objects = saved
    with pytest.raises(TypeError, match="cannot store"):
        save_checkpoint(tmp_path / "x.pt", model, None, 0, {"f": object()}, objects)
    assert not (tmp_path / "x.pt").exists()


def test_cli_reports_a_bad_checkpoint_in_one_line(root, tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    rc = main(["eval", "--data", str(root), "--split", fixtures_rede.SPLIT, "--ckpt", str(bad),
               "--quiet", "--workers", "0"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and str(bad) in err and len(err.splitlines()) == 1


def test_cli_trains_from_a_yaml_config_with_overrides(root, tmp_path):
    import yaml

    from rede.core.config import to_dict
    cfg_file = tmp_path / "tiny.yaml"
    cfg_file.write_text(yaml.safe_dump(to_dict(fixtures_rede.tiny_config(
        epochs=5, max_steps_per_epoch=1, val_fraction=0.34))))
    out = tmp_path / "run"
    assert main(["train", "--data", str(root), "--split", fixtures_rede.SPLIT, "--out", str(out),
                 "--config", str(cfg_file), "--epochs", "2", "--lr", "0.002", "--quiet"]) == 0
    state = load_checkpoint(out / "last.pt")
    assert state["epoch"] == 2 and state["step"] == 2
    assert state["config"]["epochs"] == 2 and state["config"]["lr"] == 0.002
    assert state["config"]["network"]["cnn_widths"] == [8, 16, 32, 64]
    assert state["config"]["data"]["crop_size"] == 32
    assert (out / "best.pt").is_file()
    # a changed non-resumable option is refused on --resume
    assert main(["train", "--data", str(root), "--split", fixtures_rede.SPLIT, "--out", str(out),
                 "--resume", "--lr", "0.01", "--quiet"]) == 2


def test_resume_accepts_a_section_option_added_since_when_it_is_off():
    """A checkpoint written before ``loss.confidence_weight`` existed resumes while the option
    keeps its default (off), and is refused when the option is switched on."""
    import dataclasses

    from rede.core.config import ConfigError, to_dict
    from rede.train import TrainConfig, check_resume_config

    cfg = TrainConfig()
    stored = to_dict(cfg)
    del stored["loss"]["confidence_weight"]          # as an older checkpoint has it
    check_resume_config(cfg, stored, REPO / "run" / "last.pt")
    on = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, confidence_weight=1.0))
    with pytest.raises(ConfigError, match="loss"):
        check_resume_config(on, stored, REPO / "run" / "last.pt")


def test_init_from_starts_a_new_run_from_a_checkpoints_weights(trained, root, tmp_path):
    """--init-from: the new run's first weights are the checkpoint's (a fresh optimiser and
    log); a checkpoint of other objects or another network shape is refused by name."""
    import dataclasses

    import torch

    from rede.checkpoint import load_checkpoint
    from rede.core.errors import UserError

    src = trained[1]["last"]
    cfg = fixtures_rede.tiny_config(epochs=1, max_steps_per_epoch=1, init_from=str(src),
                                    lr=1e-12, lr_min=1e-12)
    out = train(cfg, root, fixtures_rede.SPLIT, tmp_path / "ft", progress=False)
    a, b = load_checkpoint(src)["model"], load_checkpoint(out["last"])["model"]
    same = [torch.allclose(a[k], b[k], atol=1e-8) for k in a
            if a[k].is_floating_point() and "running" not in k]
    assert all(same) and load_checkpoint(out["last"])["epoch"] == 1
    wide = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, head_dims=(24,)))
    with pytest.raises(UserError, match="init-from"):
        train(wide, root, fixtures_rede.SPLIT, tmp_path / "bad", progress=False)


class _Objects:
    """A frame source stand-in: only the per-sample object ids."""
    def __init__(self, ids):
        self.ids = ids

    def __len__(self):
        return len(self.ids)

    def obj_id(self, i):
        return self.ids[i]


def test_oversample_weights_follow_the_chosen_objects():
    src = _Objects([1, 6, 2, 6, 1, 3])
    assert oversample_weights(TrainConfig(), src) is None
    assert oversample_weights(TrainConfig(oversample_objects=[6], oversample_factor=1.0),
                              src) is None
    w = oversample_weights(TrainConfig(oversample_objects=[6, 1], oversample_factor=3.0), src)
    assert w == [3.0, 3.0, 1.0, 3.0, 3.0, 1.0]
    with pytest.raises(ConfigError, match=r"oversample_objects \[9\]"):
        oversample_weights(TrainConfig(oversample_objects=[9], oversample_factor=2.0), src)
    with pytest.raises(ConfigError, match="oversample_factor"):
        TrainConfig(oversample_objects=[1], oversample_factor=0.0)


def test_training_oversamples_the_chosen_objects(root, tmp_path):
    """``train`` checks the ids against its split (an id the split lacks is an error before
    any step), weights the chosen object's samples, and trains with the weighted sampler."""
    cfg = fixtures_rede.tiny_config(epochs=1, max_steps_per_epoch=2,
                                    oversample_objects=[999], oversample_factor=2.0)
    with pytest.raises(ConfigError, match="999"):
        train(cfg, root, fixtures_rede.SPLIT, tmp_path / "bad", progress=False)
    _, train_ds, _, _ = build_datasets(cfg, root, fixtures_rede.SPLIT)
    first = int(train_ds.source.obj_id(0))
    cfg = dataclasses.replace(cfg, oversample_objects=[first], oversample_factor=50.0)
    w = oversample_weights(cfg, train_ds.source)
    ids = [int(train_ds.source.obj_id(i)) for i in range(len(train_ds))]
    assert len(set(ids)) > 1 and w == [50.0 if i == first else 1.0 for i in ids]
    assert train(cfg, root, fixtures_rede.SPLIT, tmp_path / "ok", progress=False)
