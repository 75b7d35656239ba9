"""Time pose refinement per object: the DenseFusion-style refiner and ICP.

Synthetic objects: a 10 x 6 x 4 cm box at random poses ~0.5 m from the camera; the scene is N
points of its camera-facing faces (1 mm noise), the model M surface points; initial poses are
the truth perturbed by exactly 2 cm and 10 degrees (``rede.refiner.perturb_poses``).

- refiner: ``rede.refiner.refine`` with ``--refine-iterations`` (2) iterations of an untrained
  :class:`rede.refiner.PoseRefiner` (timing does not depend on the weights) on E = 32
  embeddings, inference (no_grad), and one ``train_refiner_step`` (forward + backward, Adam);
- ICP: ``rede.icp.icp`` point-to-point ("point"), the same with coarse-to-fine matching
  ("coarse"), and point-to-plane with kNN normals ("plane"; ``estimate_normals`` timed on
  its own), reporting the mean iterations per object and the mean ADD before / after.

Milliseconds per call and per object, median over repeats after a warm-up.

    python bench/bench_refine.py --batch-sizes 1 16 --n-scene 500 --n-model 500 1000
"""
from __future__ import annotations

import argparse

import torch
from timing import timed


def _box_surface(n: int, g: torch.Generator, half: torch.Tensor):
    """n points uniformly on the faces of a box (area-weighted) and their outward normals."""
    area = torch.stack([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
    face = torch.multinomial(area, n, replacement=True, generator=g)
    axis, side = face % 3, torch.where(face < 3, 1.0, -1.0).double()
    p = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * half
    p[torch.arange(n), axis] = side * half[axis]
    normal = torch.zeros(n, 3, dtype=torch.float64)
    normal[torch.arange(n), axis] = side
    return p, normal


def _inputs(B: int, N: int, M: int, dtype, device, seed: int = 0):
    import roma

    from rede.geometry import transform_points
    from rede.refiner import perturb_poses
    g = torch.Generator().manual_seed(seed)
    half = torch.tensor([0.05, 0.03, 0.02], dtype=torch.float64)
    R = roma.random_rotmat(B, generator=g, dtype=torch.float64)
    t = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64) + 0.05 * torch.randn(
        B, 3, generator=g, dtype=torch.float64)
    scene = []
    for b in range(B):
        p, n = _box_surface(20 * N, g, half)
        pc = transform_points(R[b], t[b], p)
        seen = ((n @ R[b].T) * pc).sum(-1) < 0
        idx = torch.nonzero(seen).squeeze(1)
        idx = idx[torch.randint(len(idx), (N,), generator=g)]
        scene.append(pc[idx])
    scene = torch.stack(scene) + 0.001 * torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    model = torch.stack([_box_surface(M, g, half)[0] for _ in range(B)])
    R0, t0 = perturb_poses(R, t, 10.0, 0.02, g, fixed=True)
    cast = lambda x: x.to(dtype=dtype, device=device)  # noqa: E731
    return {k: cast(v) for k, v in dict(scene=scene, model=model, R=R, t=t, R0=R0,
                                        t0=t0).items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16], metavar="B")
    p.add_argument("--n-scene", type=int, default=500, help="scene points per object (N)")
    p.add_argument("--n-model", type=int, nargs="+", default=[500, 1000], metavar="M",
                   help="model points per object (ICP)")
    p.add_argument("--presets", nargs="+", default=["light", "densefusion"],
                   help="refiner presets to time (rede.refiner.PRESETS)")
    p.add_argument("--refine-iterations", type=int, default=2)
    p.add_argument("--icp-iterations", type=int, default=20)
    p.add_argument("--coarse-points", type=int, default=128,
                   help="also time point-to-point with coarse-to-fine matching from this many "
                        "points (with --coarse-iterations iterations); 0 = skip")
    p.add_argument("--coarse-iterations", type=int, default=30)
    p.add_argument("--emb-dim", type=int, default=32)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--skip-refiner", action="store_true")
    p.add_argument("--skip-icp", action="store_true")
    args = p.parse_args(argv)

    from rede.icp import estimate_normals, icp
    from rede.metrics import add
    from rede.refiner import PoseRefiner, RefinerConfig, refine, train_refiner_step
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"device {device}, {torch.get_num_threads()} threads, N={args.n_scene} scene points, "
          f"median of {args.repeats}")

    if not args.skip_refiner:
        head = (f"{'preset':>12} {'B':>3} | {'refine ms':>9} {'ms/obj':>7} | "
                f"{'train step ms':>13} {'ms/obj':>7}   (refiner, {args.refine_iterations} it.)")
        print(head)
        print("-" * len(head))
        for preset in args.presets:
            cfg = RefinerConfig(preset=preset, n_objects=21, emb_dim=args.emb_dim,
                                iterations=args.refine_iterations)
            refiner = PoseRefiner(cfg).to(device)
            opt = torch.optim.Adam(refiner.parameters(), lr=1e-4)
            for B in args.batch_sizes:
                x = _inputs(B, args.n_scene, 500, torch.float32, device)
                emb = torch.randn(B, args.n_scene, args.emb_dim, device=device)
                obj = torch.arange(B, device=device) % cfg.n_objects
                refiner.eval()
                with torch.no_grad():
                    t_ref, _ = timed(lambda: refine(refiner, x["scene"], emb, x["R0"], x["t0"],
                                                     obj, args.refine_iterations),
                                      device, args.repeats)
                batch = {"points": x["scene"], "R": x["R"], "t": x["t"],
                         "model_points": x["model"], "obj_index": obj,
                         "symmetric": torch.zeros(B, dtype=torch.bool, device=device)}
                t_train, _ = timed(lambda: train_refiner_step(refiner, opt, batch, x["R0"],
                                                               x["t0"], emb, cfg),
                                    device, args.repeats)
                print(f"{preset:>12} {B:>3} | {t_ref:>9.2f} {t_ref / B:>7.2f} | "
                      f"{t_train:>13.2f} {t_train / B:>7.2f}", flush=True)

    if not args.skip_icp:
        head = (f"{'mode':>7} {'B':>3} {'M':>5} | {'icp ms':>8} {'ms/obj':>7} {'iters':>5} "
                f"{'ADD0 mm':>7} {'ADD mm':>7} | {'normals ms/obj':>14}")
        print(head)
        print("-" * len(head))
        for B in args.batch_sizes:
            for M in args.n_model:
                x = _inputs(B, args.n_scene, M, torch.float32, device)
                before = float(add(x["R0"], x["t0"], x["R"], x["t"], x["model"]).mean()) * 1e3
                t_n, normals = timed(lambda: estimate_normals(x["scene"]), device, args.repeats)
                modes = [("point", dict(iterations=args.icp_iterations)),
                         ("plane", dict(iterations=args.icp_iterations, normals=normals))]
                if args.coarse_points:
                    modes.insert(1, ("coarse", dict(iterations=args.coarse_iterations,
                                                    coarse_points=args.coarse_points)))
                for mode, kw in modes:
                    t_icp, (R, t, info) = timed(
                        lambda: icp(x["R0"], x["t0"], x["model"], x["scene"], **kw),
                        device, args.repeats)
                    after = float(add(R, t, x["R"], x["t"], x["model"]).mean()) * 1e3
                    extra = f"{t_n / B:>14.2f}" if "normals" in kw else f"{'':>14}"
                    iters = float(info["object_iterations"].double().mean())
                    print(f"{mode:>7} {B:>3} {M:>5} | {t_icp:>8.1f} {t_icp / B:>7.2f} "
                          f"{iters:>5.1f} {before:>7.2f} {after:>7.2f} | {extra}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
