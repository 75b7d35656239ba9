"""Distributed training: the torchrun environment, the shard sampler, a 2-process gloo run
of ``rede train`` under ``torch.distributed.run`` against the same run in one process, and
the mixed-precision code path."""
import dataclasses
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml
from torch.utils.data import DataLoader

from rede.api import PoseEstimator
from rede.checkpoint import load_checkpoint
from rede.core.config import ConfigError, to_dict
from rede.distributed import (
    DistributedError,
    ShardSampler,
    launch_env,
    process_device,
    process_group,
)
from rede.train import build_datasets, epoch_seed, local_batch_size, train, validate
from tests import REPO
from tests.fixtures import rede as fixtures_rede

SPLIT = fixtures_rede.SPLIT


# --------------------------------------------------------------------------- plumbing
def test_launch_env_parsing():
    assert launch_env({}) is None
    env = launch_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1"})
    assert (env.rank, env.world_size, env.local_rank) == (3, 4, 1)
    env = launch_env({"WORLD_SIZE": "2", "RANK": "1"})
    assert (env.rank, env.world_size, env.local_rank) == (1, 2, 1)
    for bad in ({"WORLD_SIZE": "two"}, {"WORLD_SIZE": "2", "RANK": "2"},
                {"WORLD_SIZE": "0"}):
        with pytest.raises(DistributedError, match="WORLD_SIZE"):
            launch_env(bad)


def test_single_process_group_is_a_no_op():
    with process_group("auto", "cpu", environ={}) as d:
        assert (d.rank, d.world_size, d.enabled, d.is_main) == (0, 1, False, True)
        assert d.all_reduce_sum([1.5, 2.0]) == [1.5, 2.0]
        assert d.all_true(False) is False and d.all_gather_object({"a": 1}) == [{"a": 1}]
        model = torch.nn.Linear(2, 2)
        assert d.wrap(model) is model
    assert not torch.distributed.is_initialized()
    with pytest.raises(DistributedError, match="backend"):
        with process_group("mpi", "cpu", environ={}):
            pass
    assert process_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(DistributedError, match="CUDA"):
            process_device("cuda", 1, True)


@pytest.mark.parametrize("n, batch, world", [(22, 4, 2), (23, 4, 2), (30, 6, 3)])
def test_shards_make_up_the_one_process_batches(n, batch, world):
    """Rank r's k-th batch of batch/world samples, over all ranks, is the one-process run's
    k-th batch, for every epoch (the same permutation, dealt out round robin)."""
    seed_of = lambda e: epoch_seed(7, e, 0)   # noqa: E731
    data = list(range(n))
    samplers = [ShardSampler(data, world, r, seed_of) for r in range(world)]
    for epoch in (0, 3):
        one = DataLoader(data, batch_size=batch, shuffle=True, drop_last=True,
                         generator=torch.Generator().manual_seed(seed_of(epoch)))
        ref = [sorted(b.tolist()) for b in one]
        per_rank = []
        for s in samplers:
            s.set_epoch(epoch)
            per_rank.append([b.tolist() for b in DataLoader(data, batch_size=batch // world,
                                                            sampler=s, drop_last=True)])
        steps = n // batch          # train() stops the ranks there (padding adds no step)
        merged = [sorted(sum((r[k] for r in per_rank), [])) for k in range(steps)]
        assert merged == ref[:steps]
    assert len(set(tuple(s) for s in merged)) == steps


def test_weighted_shards_oversample_and_agree_across_ranks():
    """With weights, every rank deals out the same weighted draw: an index of weight 4 comes
    about 4x as often as one of weight 1, one of weight 0 never, and the ranks' shares
    together are the one draw of the epoch (another epoch, another draw)."""
    n, world = 400, 2
    weights = [4.0] * 100 + [1.0] * 200 + [0.0] * 100
    seed_of = lambda e: epoch_seed(3, e, 0)   # noqa: E731
    samplers = [ShardSampler(list(range(n)), world, r, seed_of, weights=weights)
                for r in range(world)]
    draws = []
    for epoch in (0, 1):
        for s in samplers:
            s.set_epoch(epoch)
        shares = [list(s) for s in samplers]
        assert all(len(sh) == n // world for sh in shares)
        order = [i for pair in zip(*shares) for i in pair]
        draws.append(order)
        heavy = sum(i < 100 for i in order) / 100
        light = sum(100 <= i < 300 for i in order) / 200
        assert not any(i >= 300 for i in order)
        assert 2.5 < heavy / light < 6.0
    assert draws[0] != draws[1]
    # the same seed draws the same order again (resumable)
    again = ShardSampler(list(range(n)), world, 0, seed_of, weights=weights)
    again.set_epoch(1)
    assert list(again) == draws[1][0::2]
    with pytest.raises(DistributedError, match="weights"):
        ShardSampler(list(range(3)), 1, 0, seed_of, weights=[1.0, -1.0, 1.0])
    with pytest.raises(DistributedError, match="weights"):
        ShardSampler(list(range(3)), 1, 0, seed_of, weights=[1.0, 1.0])


def test_global_batch_must_split_evenly():
    assert local_batch_size(16, 1) == 16 and local_batch_size(16, 4) == 4
    with pytest.raises(ConfigError, match="global batch"):
        local_batch_size(6, 4)


# --------------------------------------------------------------------------- 2-process run
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same configuration trained in one process and in two (torchrun, gloo)."""
    tmp = tmp_path_factory.mktemp("dist")
    root = fixtures_rede.build(tmp / "bop")
    # all points in the DOE residuals: no random subsets, so validation is deterministic
    cfg = fixtures_rede.tiny_config(epochs=5, pose_loss_start_epoch=3, val_fraction=0.34,
                                    n_residual_points=None, n_residual_model_points=None)
    one = train(cfg, root, SPLIT, tmp / "one", progress=False)
    proc = _train_in_two_processes(cfg, root, tmp / "two")
    return root, cfg, one, tmp / "two", proc


def _train_in_two_processes(cfg, root, out) -> subprocess.CompletedProcess:
    """``rede train`` with ``cfg`` under ``torch.distributed.run``, two processes (gloo)."""
    cfg_file = out.parent / f"{out.name}.yaml"
    cfg_file.write_text(yaml.safe_dump(to_dict(cfg)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
         f"--master_port={_free_port()}", "-m", "rede.cli", "train", "--data", str(root),
         "--split", SPLIT, "--out", str(out), "--config", str(cfg_file)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_two_processes_write_one_run_folder(runs):
    _, cfg, _, out, proc = runs
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "config.yaml", "curves.png",
                                                      "last.pt", "log.csv"]
    log = (out / "log.csv").read_text().splitlines()
    assert sum(line.startswith("epoch,") for line in log) == 1         # one header
    epochs = [line.split(",")[0] for line in log[1:] if ",epoch," in line]
    assert epochs == [str(e) for e in range(cfg.epochs)]                # no duplicate rows
    # rank 0 alone prints
    out_lines, log_lines = proc.stdout.splitlines(), proc.stderr.splitlines()
    assert sum(line.startswith("training on ") for line in log_lines) == 1   # rank 0 logs
    assert "2 processes (gloo)" in proc.stderr
    assert sum(line.startswith("epoch ") for line in log_lines) == cfg.epochs
    assert sum(line.startswith("wrote ") for line in out_lines) == 1
    state = load_checkpoint(out / "last.pt")
    assert state["epoch"] == cfg.epochs and state["config"]["batch_size"] == cfg.batch_size


def test_two_processes_train_like_one(runs):
    """Same seed, same global batch: the same initial weights and the same samples in every
    step.  On the CPU the one difference is BatchNorm: PyTorch's SyncBatchNorm is CUDA-only,
    so each gloo process normalises over its 2 samples instead of the batch of 4.  That
    moves the epoch losses by up to ~12 % here (0.7 % in the first epoch, which starts from
    identical weights); the tolerance, 25 %, is well below the 2-fold fall of the offset loss
    over the first epochs, and a wrong reduction (summed instead of averaged gradients or
    losses, or unsynchronised replicas: see the validation test) lands far outside it."""
    _, cfg, one, out, _ = runs
    two = load_checkpoint(out / "last.pt")["history"]
    one = one["history"]
    assert [h["step"] for h in two] == [h["step"] for h in one]       # same steps per epoch
    for curve in (one, two):
        assert curve[2]["offset"] < 0.6 * curve[0]["offset"]          # both decrease
        assert curve[-1]["offset"] < 0.6 * curve[0]["offset"]
        assert all(h["pose"] == 0 for h in curve[:3]) and all(h["pose"] > 0 for h in curve[3:])
    assert two[0]["loss"] == pytest.approx(one[0]["loss"], rel=0.03)
    for a, b in zip(one, two):
        for key in ("loss", "offset", "pose"):
            assert b[key] == pytest.approx(a[key], rel=0.25, abs=1e-9), (a["epoch"], key)


def test_replicas_stay_in_sync(runs):
    """Validation is split between the processes and gathered: it equals validating rank 0's
    final checkpoint in one process only if rank 1 held the same weights and BatchNorm
    statistics."""
    root, cfg, _, out, _ = runs
    state = load_checkpoint(out / "last.pt")
    _, _, val_ds, _ = build_datasets(cfg, root, SPLIT)
    from rede.doe import MINIMAL_BANK  # training validates on it
    est = PoseEstimator.from_checkpoint(out / "last.pt", temperature=cfg.temperature,
                                        bank_sizes=MINIMAL_BANK, n_residual_points=None,
                                        n_model_points=None, distance_field=cfg.distance_field,
                                        seed=cfg.seed)
    val = validate(est, val_ds, cfg.val_max_samples, cfg.batch_size // 2, 0, False)
    last = state["history"][-1]
    assert last["val_count"] == val["count"] == len(val_ds)
    for k in ("adds_auc", "add_s_auc", "adds_below_2cm", "add_s_below_01d"):
        assert last[f"val_{k}"] == pytest.approx(val[k], abs=1e-3), k
    aucs = [h["val_add_s_auc"] for h in state["history"]]
    assert len(set(np.round(aucs, 6))) > 1          # the metric moves: the check can fail


def test_which_runs_leave_a_parameter_without_gradient():
    """Only the confidence head can go without a gradient: before the pose loss, unless the
    confidence loss trains it."""
    from rede.loss import LossConfig
    from rede.train import every_step_trains_every_parameter as every

    cfg = fixtures_rede.tiny_config(pose_loss_start_epoch=3)
    assert not every(cfg, 0) and not every(cfg, 2)
    assert every(cfg, 3) and every(cfg, 5)                      # resumed after the switch
    with_conf = dataclasses.replace(cfg, loss=LossConfig(confidence_weight=1.0))
    assert every(with_conf, 0)
    no_pose = dataclasses.replace(cfg, loss=LossConfig(use_pose_loss=False))
    assert not every(no_pose, 5)


def test_two_processes_skip_the_unused_parameter_search_when_all_train(runs, tmp_path):
    """With the confidence loss on from the first step, DDP runs without
    ``find_unused_parameters``: a parameter without gradient would stop the run with
    DDP's reduction error, and PyTorch's warning about a needless search is gone.  The
    shared run (pose loss from epoch 3, so the confidence head idles at first) still needs
    the search: it would stop with that error without it."""
    from rede.loss import LossConfig

    root, cfg, _, _, _ = runs
    warning = "find_unused_parameters=True was specified"   # printed by every such run before
    cfg = dataclasses.replace(cfg, epochs=2, max_steps_per_epoch=3, val_fraction=0.0,
                              loss=LossConfig(confidence_weight=1.0))
    proc = _train_in_two_processes(cfg, root, tmp_path / "conf")
    assert warning not in proc.stderr
    state = load_checkpoint(tmp_path / "conf" / "last.pt")
    assert state["epoch"] == 2 and all(np.isfinite(h["loss"]) for h in state["history"])


# --------------------------------------------------------------------------- mixed precision
def test_amp_on_the_cpu_is_bf16_autocast_without_a_scaler():
    from rede.train import _amp

    cpu = torch.device("cpu")
    assert _amp(fixtures_rede.tiny_config(amp=False), cpu) == (None, None)
    assert _amp(fixtures_rede.tiny_config(amp=True, amp_dtype="bf16"), cpu) == (torch.bfloat16, None)
    with pytest.raises(ConfigError, match="'fp16' is not supported on the CPU"):
        _amp(fixtures_rede.tiny_config(amp=True, amp_dtype="fp16"), cpu)
    with pytest.raises(ConfigError, match="amp_dtype"):
        fixtures_rede.tiny_config(amp_dtype="fp8")


def test_amp_code_path_with_a_grad_scaler(tmp_path, monkeypatch):
    """The CUDA mixed-precision path (autocast around the network, float32 DOE and loss,
    GradScaler, its state in last.pt and back on --resume), run on the CPU's bf16 autocast."""
    import rede.train

    root = fixtures_rede.build(tmp_path / "bop", n_scenes=1)
    calls = []

    def cpu_amp(cfg, device):
        calls.append(device.type)
        # the scale doubles after every finite step: it counts the steps it has seen
        return torch.bfloat16, torch.amp.GradScaler("cpu", init_scale=256.0, growth_interval=1)

    monkeypatch.setattr(rede.train, "_amp", cpu_amp)
    cfg = fixtures_rede.tiny_config(epochs=2, pose_loss_start_epoch=1, max_steps_per_epoch=2,
                                    amp=True)
    out = tmp_path / "run"
    hist = train(cfg, root, SPLIT, out, progress=False)["history"]
    assert calls == ["cpu"] and all(np.isfinite(h["loss"]) and h["pose"] > 0 for h in hist[1:])
    state = load_checkpoint(out / "last.pt")
    steps = state["step"]
    assert steps >= 2 and state["extra"]["grad_scaler"]["scale"] == 256.0 * 2 ** steps
    resumed = train(dataclasses.replace(cfg, epochs=3), root, SPLIT, out, progress=False,
                    resume=True)
    state = load_checkpoint(out / "last.pt")
    assert resumed["epochs_run"] == 1 and state["epoch"] == 3 and state["step"] > steps
    assert state["extra"]["grad_scaler"]["scale"] == 256.0 * 2 ** state["step"]  # not reset
