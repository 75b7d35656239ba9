"""Time REDE inference per object: preprocessing, network, DOE, refiner and ICP.

For each batch size B (objects of one frame estimated together) it times, median over
repeats after a warm-up, on synthetic inputs of the checkpoint's (or the light preset's) sizes:

- ``crop``: :func:`rede.data.crop_and_sample` of one object in a 640 x 480 frame;
- ``network``: :class:`rede.network.REDENet` forward pass on B crops;
- ``doe``: :func:`rede.doe.estimate_pose` (keypoints, solver bank, candidate residuals,
  aggregation) on the network's output;
- ``refiner``: :func:`rede.refiner.refine` (the checkpoint's refiner, else an untrained one
  of ``--refiner-preset``: the cost does not depend on the weights) from the DOE pose;
- ``icp``: :func:`rede.icp.icp` (the estimator's settings) from the refined pose, with the
  mean number of iterations it ran (it stops early once every object has converged);
- ``score``: the pose score of :class:`rede.api.PoseEstimator`;
- ``full``: :meth:`rede.api.PoseEstimator.estimate_batch` with refiner and ICP on (the one
  inference path, which also checks that the pieces add up);

and prints milliseconds per call, each stage's share of network + DOE + refiner + ICP, and
milliseconds per object.  Target: network + DOE + refiner <= 30 ms per object on the CPU
(ICP is optional and reported on its own).

    python bench/bench_inference.py --batch-sizes 1 16 --threads 2
    python bench/bench_inference.py --ckpt runs/ycb_ref/refined.pt
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from timing import timed

TARGET_MS = 30.0




def _box_surface(n: int, half, rng: np.random.Generator) -> np.ndarray:
    p = rng.uniform(-1, 1, (n, 3)) * half
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -1.0, 1.0) * half[axis]
    return p


def _with_refiner(est, args):
    """``est`` with refiner and ICP on (an untrained refiner when it has none)."""
    import dataclasses

    from rede.api import PoseEstimator
    from rede.refiner import PoseRefiner, RefinerConfig

    refiner = est.refiner
    if refiner is None:
        torch.manual_seed(0)
        refiner = PoseRefiner(RefinerConfig(preset=args.refiner_preset,
                                            n_objects=len(est.objects),
                                            emb_dim=est.model.cfg.emb_dim)).eval()
    settings = dataclasses.replace(est.settings, refine=True, icp=True,
                                   refine_iterations=args.refine_iterations,
                                   icp_iterations=args.icp_iterations)
    return PoseEstimator(est.model, est.objects, est.data_cfg, settings, est.device,
                         refiner=refiner)


def _estimator(args):
    from rede.api import EstimatorSettings, PoseEstimator
    from rede.data import DataConfig
    from rede.evaluate import distance_field_settings
    from rede.keypoints import ObjectInfo, ObjectTable, model_keypoints
    from rede.network import NetworkConfig, REDENet

    overrides = {"method": args.method}
    if args.bank_sizes is not None:
        overrides["bank_sizes"] = tuple(args.bank_sizes)
    if args.n_residual_points is not None:
        overrides["n_residual_points"] = None if args.n_residual_points <= 0 \
            else args.n_residual_points
    if args.n_residual_model_points is not None:
        overrides["n_model_points"] = None if args.n_residual_model_points <= 0 \
            else args.n_residual_model_points
    overrides.update(distance_field_settings(args.distance_field))
    if args.ckpt:
        return PoseEstimator.from_checkpoint(args.ckpt, device=args.device, **overrides)
    rng = np.random.default_rng(0)
    half = np.array([0.05, 0.03, 0.02])
    objects = {}
    for obj_id in range(1, args.objects + 1):
        pts = _box_surface(max(4096, args.model_points), half, rng)
        objects[obj_id] = ObjectInfo(obj_id, pts[:args.model_points].astype(np.float32),
                                     model_keypoints(pts).astype(np.float32),
                                     float(2 * np.linalg.norm(half)), False,
                                     np.zeros((0, 4, 4), np.float32), ())
    torch.manual_seed(0)
    net = REDENet(NetworkConfig(preset=args.preset, n_objects=args.objects))
    data = DataConfig(num_points=args.num_points, crop_size=args.crop_size,
                      n_model_points=args.model_points)
    return PoseEstimator(net, ObjectTable(objects), data, EstimatorSettings(**overrides),
                         args.device)


def _frame(rng: np.random.Generator, H: int = 480, W: int = 640):
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 0.7, np.float32) + rng.normal(0, 0.002, (H, W)).astype(np.float32)
    v, u = np.mgrid[0:H, 0:W]
    mask = (u - 320) ** 2 + (v - 240) ** 2 < 60 ** 2
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    return rgb, depth, mask, K


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16], metavar="B")
    p.add_argument("--ckpt", help="time this checkpoint (default: an untrained network)")
    p.add_argument("--preset", default="light", help="network preset without --ckpt")
    p.add_argument("--objects", type=int, default=21, help="object heads without --ckpt")
    p.add_argument("--num-points", type=int, default=500, help="points per object (N)")
    p.add_argument("--crop-size", type=int, default=128, help="crop side, pixels")
    p.add_argument("--model-points", type=int, default=500, help="model points per object (M)")
    p.add_argument("--method", choices=("doe", "svd", "ransac"), default="doe")
    p.add_argument("--bank-sizes", type=int, nargs="+", default=None, metavar="SIZE",
                   help="DOE solver bank subset sizes (default: rede.api.EstimatorSettings)")
    p.add_argument("--distance-field", type=int, default=None, metavar="N",
                   help="DOE residuals from distance fields of N nodes per axis; 0: k-d-tree "
                        "queries (default: rede.api.EstimatorSettings)")
    p.add_argument("--n-residual-points", type=int, default=None,
                   help="scene points scoring the DOE candidates (0: all; default: the "
                        "estimator's setting)")
    p.add_argument("--n-residual-model-points", type=int, default=None,
                   help="model points scoring the DOE candidates (0: all)")
    p.add_argument("--refiner-preset", default="light",
                   help="untrained refiner to time when the checkpoint has none")
    p.add_argument("--refine-iterations", type=int, default=None,
                   help="refiner iterations (default: the refiner's, 2)")
    p.add_argument("--icp-iterations", type=int, default=20, help="ICP iterations (at most)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    from rede.data import crop_and_sample
    from rede.doe import estimate_pose
    from rede.icp import icp
    from rede.refiner import refine

    est = _with_refiner(_estimator(args), args)
    est.model.eval()
    cfg, s = est.data_cfg, est.settings
    n_refine = est.refiner.cfg.iterations if s.refine_iterations is None else s.refine_iterations
    rng = np.random.default_rng(0)
    rgb, depth, mask, K = _frame(rng)
    crop_ms, crop = timed(lambda: crop_and_sample(rgb, depth, mask, K, cfg,
                                                   np.random.default_rng(0)), device,
                           args.repeats)
    M = est.model_points(torch.tensor(est.obj_ids[:1])).shape[1]
    res = est.distance_field
    res = "k-d tree" if res is None else f"distance field {res}^3"
    print(f"device {device}, {torch.get_num_threads()} threads, preset "
          f"{est.model.cfg.preset}, N={cfg.num_points} points, {cfg.crop_size} px crops, "
          f"M={M} model points, method {s.method}, bank sizes {est.bank_sizes}, residual "
          f"subsets {s.n_residual_points} scene / {s.n_model_points} model points ({res}), refiner "
          f"{est.refiner.cfg.preset} x {n_refine}, ICP <= {s.icp_iterations} it.; median of {args.repeats}")
    print(f"crop_and_sample (640x480 frame, 120 px object): {crop_ms:.2f} ms per object")
    head = (f"{'B':>3} | {'network':>8} {'doe':>8} {'refiner':>8} {'icp':>8} {'it.':>4} "
            f"{'score':>7} {'full':>8} | {'net %':>5} {'doe %':>5} {'ref %':>5} {'icp %':>5} | "
            f"{'ms/obj':>6} {'+icp':>6} | target <= {TARGET_MS:.0f} ms/obj")
    print(head)
    print("-" * len(head))
    ids = est.obj_ids
    for B in args.batch_sizes:
        obj = torch.tensor([ids[i % len(ids)] for i in range(B)])
        batch = {"rgb": torch.from_numpy(np.stack([crop["rgb"]] * B)).to(device),
                 "points": torch.from_numpy(np.stack([crop["points"]] * B)).to(device),
                 "choose": torch.from_numpy(np.stack([crop["choose"]] * B)).to(device),
                 "obj_id": obj}
        idx = est.head_index(obj)
        kps, mp = est.keypoints(obj), est.model_points(obj)
        with torch.no_grad():
            net_ms, out = timed(lambda: est.model(batch["rgb"], batch["points"],
                                                   batch["choose"], idx), device, args.repeats)

            def doe():
                g = torch.Generator(device).manual_seed(0)
                return estimate_pose(batch["points"], out["offsets"], out["conf"], kps, mp,
                                     temperature=s.temperature, doe_keypoints=s.doe_keypoints,
                                     method=s.method, n_residual_points=s.n_residual_points,
                                     n_model_points=s.n_model_points,
                                     bank_sizes=s.bank(kps.shape[-2]),
                                     residual_field=est.residual_field(idx), generator=g)

            doe_ms, pose = timed(doe, device, args.repeats)
            ref_ms, (R, t) = timed(lambda: refine(est.refiner, batch["points"],
                                                   out["embedding"], pose.R, pose.t, idx,
                                                   n_refine), device, args.repeats)
            icp_ms, (_, _, info) = timed(lambda: icp(
                R.double(), t.double(), mp, batch["points"], iterations=s.icp_iterations,
                max_distance=s.icp_max_distance, min_distance=s.icp_min_distance,
                trim=s.icp_trim), device, args.repeats)
            score_ms, _ = timed(lambda: est.score(batch, pose), device, args.repeats)
            full_ms, _ = timed(lambda: est.estimate_batch(
                batch, torch.Generator(device).manual_seed(0)), device, args.repeats)
        parts = net_ms + doe_ms + ref_ms + icp_ms
        per_obj = (net_ms + doe_ms + ref_ms) / B
        flag = "ok" if per_obj <= TARGET_MS else "over"
        iters = float(info["object_iterations"].double().mean())
        print(f"{B:>3} | {net_ms:>8.2f} {doe_ms:>8.2f} {ref_ms:>8.2f} {icp_ms:>8.2f} "
              f"{iters:>4.0f} {score_ms:>7.2f} {full_ms:>8.2f} | "
              + " ".join(f"{100 * x / parts:>5.1f}" for x in (net_ms, doe_ms, ref_ms, icp_ms))
              + f" | {per_obj:>6.2f} {parts / B:>6.2f} | {flag}")
    print("(columns: ms per call of B objects; full = estimate_batch with refiner and ICP; "
          "ms/obj = network + DOE + refiner per object, +icp with ICP)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
