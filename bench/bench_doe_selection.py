"""How much of the DOE's candidate bank the residual score turns into accuracy.

The network runs once over the samples; then the pose is solved from its keypoints by each of:

- one SVD over all K keypoints (the confidence-weighted keypoints, as DOE uses them);
- the paper's bank of minimal solvers, C(K, 3) Kabsch fits, weighted by their residuals on
  random subsets of 128 scene / 256 model points (:func:`rede.doe.estimate_pose`; the
  inference default until 2026-12-24, and the row the shipping rule compares);
- the default path of :class:`rede.api.EstimatorSettings` (its ``bank_sizes``,
  ``n_residual_points``, ``n_model_points``);
- larger banks: the minimal fits plus every fit on ``K - j`` keypoints for each given ``j``
  and the fit on all K (``--drop 1 2`` adds the leave-one-out and leave-two-out fits), scored
  and weighted the same way, on the default path's points;
- other scorings of the minimal bank (``--scoring``), each on all scene and model points:
  ``mean`` (the paper's, without subsets), ``trunc:T`` (distances capped at T metres),
  ``median``, ``inlier:T`` (the fraction of scene points farther than T), and ``colour:L``
  (the mean distance to the dense textured surface samples minus L metres times the colour
  correlation of the points within 1 cm, as :mod:`rede.multistart` verifies hypotheses);
- the default path at other softmax temperatures of the candidate weights (``--temperatures``,
  metres; the default: ``rede.doe.INFERENCE_TEMPERATURE``);
- the default path with each candidate's residual plus ``mu`` times its keypoint
  disagreement, the mean distance from the K predicted keypoints to the model keypoints under
  the candidate pose (``--keypoint-weights mu ...``): the network's own evidence, the votes
  that the candidate's subset left out, beside the geometry's;
- the **oracle pick**: the candidate of the bank (minimal fits + the all-K fit) with the
  smallest ADD(-S) error, an upper bound on what any scoring of this bank can reach.

It prints, per solver, the mean over objects of ADD-S AUC, ADD(-S) AUC, ADD(-S) < 0.1 d and the
rotation median of the non-symmetric objects, and its milliseconds per object (one thread, the
residuals of all candidates included).  ``--split train`` scores the validation scenes that
training holds out (``--val-fraction``, ``--seed`` as the run's), the place to choose settings;
the test split is for confirming them.

    python bench/bench_doe_selection.py --ckpt checkpoints/ycb_light/model.pt \\
        --data data/ycb_sim --split train --max-samples 300 --mask gt --drop 1 2
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

#: The scene / model point subsets of the minimal-bank row (the inference default until
#: 2026-12-24, and training's): the row that the checkpoint shipping rule compares.
MINIMAL_ROW_POINTS = (128, 256)


def network_outputs(pe, dataset, indices, batch_size: int) -> list[dict]:
    """Run the network once over ``indices`` of ``dataset`` -> per batch {points, offsets,
    conf, obj_id, symmetric, R, t, model_kps, model_points, colours (B, N, 3) in [0, 1]}."""
    from rede.data import IMAGENET_MEAN, IMAGENET_STD
    from rede.evaluate import EvalItems, collate_eval
    from rede.multistart import observed_colours

    loader = torch.utils.data.DataLoader(EvalItems(dataset, indices), batch_size=batch_size,
                                         collate_fn=collate_eval)
    batches = []
    pe.model.eval()
    with torch.no_grad():
        for chunk in loader:
            b = chunk["batch"]
            if b is None:
                continue
            obj_id = torch.as_tensor(b["obj_id"])
            out = pe.model(b["rgb"], b["points"], b["choose"], pe.head_index(obj_id))
            colours = observed_colours(b["rgb"].float(), b["choose"],
                                       torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD))
            batches.append(dict(points=b["points"], offsets=out["offsets"], conf=out["conf"],
                                obj_id=obj_id, R=b["R"].double(), t=b["t"].double(),
                                colours=colours,
                                symmetric=torch.tensor([pe.objects[int(o)].symmetric
                                                        for o in obj_id]),
                                model_kps=pe.keypoints(obj_id).float(),
                                model_points=pe.model_points(obj_id).float()))
    return batches


def score(pe, batches, solve) -> dict:
    """``solve(batch) -> (R, t)`` over the cached batches -> mean-over-objects metrics
    (:func:`rede.evaluate.summarize`, the tables ``rede eval`` prints)."""
    from rede import metrics
    from rede.evaluate import summarize

    cols = {k: [] for k in ("obj_id", "add", "adds", "add_or_adds", "rot_err_deg")}
    seconds = 0.0
    for b in batches:
        t0 = time.perf_counter()
        R, t = solve(b)
        seconds += time.perf_counter() - t0
        R, t, pts = R.double(), t.double(), b["model_points"].double()
        cols["obj_id"].append(b["obj_id"].numpy())
        cols["add"].append(metrics.add(R, t, b["R"], b["t"], pts).numpy())
        cols["adds"].append(metrics.adds(R, t, b["R"], b["t"], pts).numpy())
        cols["add_or_adds"].append(metrics.add_or_adds(R, t, b["R"], b["t"], pts,
                                                       b["symmetric"]).numpy())
        cols["rot_err_deg"].append(metrics.rotation_error_deg(R, b["R"]).numpy())
    samples = {k: np.concatenate(v) for k, v in cols.items()}
    samples["diameter"] = np.array([pe.objects[int(o)].diameter for o in samples["obj_id"]])
    samples["symmetric"] = np.array([pe.objects[int(o)].symmetric for o in samples["obj_id"]])
    summary = summarize(samples)
    mean = summary["mean"]
    return {"adds_auc": mean["adds_auc"], "add_s_auc": mean["add_s_auc"],
            "add_s_below_01d": mean["add_s_below_01d"],
            "rot_median_deg": summary["rotation"]["all"]["rot_median_deg"],
            "ms_per_object": 1000 * seconds / max(1, len(samples["obj_id"]))}


def scoring(pe, spec: str):
    """``solve(batch) -> (R, t)``: the minimal bank weighted by the scoring ``spec`` (see the
    module docstring), all scene points, all model points (``colour:L``: the dense surface
    samples the checkpoint carries)."""
    from scipy.spatial import cKDTree

    from rede.doe import (
        aggregate_keypoints,
        aggregate_poses,
        candidate_point_distances,
        solver_bank,
    )
    from rede.geometry import inverse_transform_points
    from rede.multistart import colour_features, weighted_correlation

    kind, _, arg = spec.partition(":")
    value = float(arg) if arg else None
    if kind not in ("mean", "trunc", "median", "inlier", "colour") or \
            (kind in ("trunc", "inlier", "colour")) != (value is not None):
        raise SystemExit(f"--scoring {spec!r}: want mean, median, trunc:T, inlier:T or colour:L")
    surfaces = {}

    def surface(obj_id: int):
        if obj_id not in surfaces:
            o = pe.objects[obj_id]
            if o.surface_points is None or o.surface_colours is None:
                raise SystemExit(f"--scoring colour: object {obj_id} has no surface colours")
            surfaces[obj_id] = (cKDTree(o.surface_points),
                                torch.from_numpy(o.surface_colours.astype(np.float64) / 255))
        return surfaces[obj_id]

    def solve(b):
        if b["offsets"].ndim == 5:
            raise SystemExit("--scoring: not for an ensemble checkpoint")
        kps = aggregate_keypoints(b["points"], b["offsets"], b["conf"],
                                  weighted=pe.settings.doe_keypoints)
        Rc, tc = solver_bank(b["model_kps"], kps)
        Bn, C = Rc.shape[:2]
        N = b["points"].shape[1]
        if kind == "colour":
            local = inverse_transform_points(Rc, tc, b["points"].unsqueeze(1))   # (B, C, N, 3)
            res = torch.zeros(Bn, C, dtype=torch.float64)
            observed = colour_features(b["colours"].double())
            for i in range(Bn):
                tree, cols = surface(int(b["obj_id"][i]))
                d, j = tree.query(local[i].reshape(-1, 3).double().numpy())
                d = torch.from_numpy(d).view(C, N)
                model_cols = colour_features(cols[torch.from_numpy(j).view(C, N)])
                corr = weighted_correlation(observed[i].expand(C, N, 3), model_cols,
                                            (d < 0.01).double())
                res[i] = d.mean(-1) - value * corr
        else:
            d = candidate_point_distances(Rc, tc, b["model_points"], b["points"])
            res = {"mean": lambda: d.mean(-1), "median": lambda: d.median(-1).values,
                   "trunc": lambda: d.clamp(max=value).mean(-1),
                   "inlier": lambda: (d > value).float().mean(-1) * value}[kind]()
        res = res.to(Rc.dtype)
        return aggregate_poses(Rc, tc, res, pe.settings.temperature)
    return solve


def keypoint_disagreement(R: torch.Tensor, t: torch.Tensor, model_kps: torch.Tensor,
                          kps: torch.Tensor) -> torch.Tensor:
    """Mean distance from the predicted keypoints to the model keypoints under each
    candidate pose: R (B, C, 3, 3), t (B, C, 3), model_kps (B, K, 3), kps (B, K, 3) -> (B, C)
    metres."""
    moved = torch.einsum("bcij,bkj->bcki", R, model_kps.to(R.dtype)) + t.unsqueeze(-2)
    return (moved - kps.to(R.dtype).unsqueeze(1)).norm(dim=-1).mean(-1)


def solvers(pe, drops, seed: int, scorings=(), temperatures=(), keypoint_weights=()):
    """{name: solve(batch) -> (R, t)} of the compared pose solvers."""
    from rede import metrics
    from rede.doe import (
        MINIMAL_BANK,
        aggregate_keypoints,
        estimate_pose,
        kabsch,
        n_candidates,
        solver_bank,
    )

    s = pe.settings
    g = torch.Generator().manual_seed(seed)

    def kps_of(b):          # an ensemble's (E, B, K, 3): the members' mean, as estimate_pose
        kps = aggregate_keypoints(b["points"], b["offsets"], b["conf"],
                                  weighted=s.doe_keypoints)
        return kps.mean(0) if kps.ndim == 4 else kps

    def svd(b):
        return kabsch(b["model_kps"], kps_of(b))

    def doe(sizes, n_scene, n_model, temperature=s.temperature):
        def solve(b):
            # all model points: the estimator's distance fields where its settings use them
            field = pe.residual_field(pe.head_index(b["obj_id"])) if n_model is None else None
            est = estimate_pose(b["points"], b["offsets"], b["conf"], b["model_kps"],
                                b["model_points"], temperature=temperature,
                                doe_keypoints=s.doe_keypoints, bank_sizes=sizes,
                                n_residual_points=n_scene, n_model_points=n_model,
                                residual_field=field, generator=g)
            return est.R, est.t
        return solve

    def oracle(b):
        K = b["model_kps"].shape[1]
        Rc, tc = solver_bank(b["model_kps"], kps_of(b), (3, K))
        pts = b["model_points"].double()
        err = torch.stack([metrics.add_or_adds(Rc[:, c].double(), tc[:, c].double(), b["R"],
                                               b["t"], pts, b["symmetric"])
                           for c in range(Rc.shape[1])], 1)
        best = err.argmin(1)
        ar = torch.arange(len(best))
        return Rc[ar, best], tc[ar, best]

    K = pe.n_keypoints
    pts = lambda n: "all" if n is None else n                     # noqa: E731
    out = {"one SVD over all keypoints": svd,
           f"DOE, minimal bank (C({K},3))": doe(MINIMAL_BANK, *MINIMAL_ROW_POINTS),
           f"DOE, default: sizes {s.bank(K)}, {pts(s.n_residual_points)}/"
           f"{pts(s.n_model_points)} pts": doe(s.bank(K), s.n_residual_points,
                                                s.n_model_points)}
    for d in drops:
        sizes = (3, *sorted({K - j for j in range(1, d + 1)}), K)
        out[f"DOE, sizes {sizes} ({n_candidates(K, sizes)} fits)"] = doe(
            sizes, s.n_residual_points, s.n_model_points)
    for spec in scorings:
        out[f"DOE, minimal bank, scored by {spec}, all points"] = scoring(pe, spec)
    for temp in temperatures:
        out[f"DOE, default path, temperature {temp * 1000:g} mm"] = doe(
            s.bank(K), s.n_residual_points, s.n_model_points, temp)
    def with_keypoints(mu):
        from rede.doe import aggregate_poses

        def solve(b):           # the default path's bank and residuals, re-weighted
            field = pe.residual_field(pe.head_index(b["obj_id"]))
            est = estimate_pose(b["points"], b["offsets"], b["conf"], b["model_kps"],
                                b["model_points"], temperature=s.temperature,
                                doe_keypoints=s.doe_keypoints, bank_sizes=s.bank(K),
                                n_residual_points=s.n_residual_points,
                                n_model_points=s.n_model_points, residual_field=field,
                                generator=g)
            Rc, tc = est.candidates_R, est.candidates_t
            res = est.residuals + mu * keypoint_disagreement(Rc, tc, b["model_kps"],
                                                             est.keypoints)
            return aggregate_poses(Rc, tc, res, s.temperature)
        return solve

    for mu in keypoint_weights:
        out[f"DOE, default path, + {mu:g} x keypoint disagreement"] = with_keypoints(mu)
    out["oracle pick among the minimal fits + all-K fit"] = oracle
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="checkpoint (model.pt / RUN/best.pt)")
    p.add_argument("--data", required=True, type=Path, help="BOP data set folder")
    p.add_argument("--split", default="train",
                   help="split; 'train' scores its held-out validation scenes (default)")
    p.add_argument("--val-fraction", type=float, default=0.1,
                   help="with --split train: the fraction of scenes training held out")
    p.add_argument("--mask", choices=["gt", "noisy"], default="gt", help="object masks")
    p.add_argument("--max-samples", type=int, default=300, help="evenly spread samples")
    p.add_argument("--drop", type=int, nargs="*", default=[1, 2],
                   help="larger banks to compare: minimal fits + fits on K-1..K-j keypoints "
                        "+ the all-K fit, one bank per j")
    p.add_argument("--scoring", nargs="*", default=[], metavar="SPEC",
                   help="other scorings of the minimal bank: mean, median, trunc:T, inlier:T "
                        "(T metres), colour:L (L metres per unit of colour correlation)")
    p.add_argument("--temperatures", type=float, nargs="*", default=[], metavar="T",
                   help="the default path at these softmax temperatures of the candidate "
                        "weights, metres (the default path's own: rede.doe.INFERENCE_TEMPERATURE)")
    p.add_argument("--keypoint-weights", type=float, nargs="*", default=[], metavar="MU",
                   help="the default path scored by residual + MU x the candidate's keypoint "
                        "disagreement (metres per metre)")
    p.add_argument("--distance-field", type=int, default=None, metavar="N",
                   help="the rows on all model points read the residuals from distance fields "
                        "of N nodes per axis; 0: k-d-tree queries (default: "
                        "rede.api.EstimatorSettings)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--seed", type=int, default=0, help="run seed (validation scenes, subsets)")
    args = p.parse_args(argv)
    if any(not t > 0 for t in args.temperatures):
        p.error(f"--temperatures must be > 0 metres, got {args.temperatures}")
    torch.set_num_threads(1)

    from rede.api import PoseEstimator
    from rede.data import BOPFrameSource, PoseDataset
    from rede.evaluate import distance_field_settings, evenly_spaced
    from rede.train import SceneSubset, split_scenes

    pe = PoseEstimator.from_checkpoint(args.ckpt, refine=False,
                                       **distance_field_settings(args.distance_field))
    cfg = dataclasses.replace(pe.data_cfg, mask_source=args.mask, augment=False)
    source = BOPFrameSource(args.data, args.split, cfg.min_visib_fract, cfg.min_valid_points,
                            pe.obj_ids)
    where = args.split
    if args.split == "train":
        scenes = sorted(set(int(s) for s in source.refs[:, 0]))
        _, val = split_scenes(scenes, args.val_fraction, args.seed)
        source, where = SceneSubset(source, val), f"{len(val)} held-out scenes of 'train'"
    dataset = PoseDataset(source, pe.objects, cfg, train=False, seed=args.seed)
    indices = evenly_spaced(len(dataset), args.max_samples)
    batches = network_outputs(pe, dataset, indices, args.batch_size)
    n = sum(len(b["obj_id"]) for b in batches)
    res = pe.distance_field
    res = "k-d tree" if res is None else f"distance field {res}^3"
    print(f"{args.ckpt}: {n} samples of {where}, {args.mask} masks, network alone "
          f"(no refiner, no ICP); residuals on all model points: {res}")
    print(f"{'pose solver':52s} {'ADD-S AUC':>9s} {'ADD(-S) AUC':>11s} {'<0.1d':>6s} "
          f"{'rot med':>7s} {'ms/obj':>6s}")
    for name, solve in solvers(pe, args.drop, args.seed, args.scoring, args.temperatures,
                               args.keypoint_weights).items():
        r = score(pe, batches, solve)
        print(f"{name:52s} {r['adds_auc']:9.2f} {r['add_s_auc']:11.2f} "
              f"{r['add_s_below_01d']:6.2f} {r['rot_median_deg']:7.1f} {r['ms_per_object']:6.1f}",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
