"""Time the DOE pose core: ``rede.doe.estimate_pose`` and the split between its steps.

For each batch size B and model cloud size M it builds B synthetic objects (a 10 x 6 x 4 cm
box, N scene points, K = 9 keypoints, 2 of them outliers), then reports milliseconds per call
and per object for the whole ``estimate_pose`` and for its steps (keypoint aggregation, solver
bank, candidate residuals, pose aggregation), median over repeats after a warm-up.

    python bench/bench_doe.py --batch-sizes 1 16 --n-scene 500 --n-model 500 1000 2000
"""
from __future__ import annotations

import argparse

import torch
from timing import timed


def _inputs(B: int, N: int, M: int, K: int, dtype, device, seed: int = 0):
    import roma

    from rede.geometry import transform_points
    g = torch.Generator().manual_seed(seed)
    half = torch.tensor([0.05, 0.03, 0.02], dtype=torch.float64)

    def surface(n):  # points on the box faces
        p = (torch.rand(B, n, 3, generator=g, dtype=torch.float64) * 2 - 1) * half
        axis = torch.randint(0, 3, (B, n), generator=g)
        side = torch.where(torch.rand(B, n, generator=g) < 0.5, -1.0, 1.0).double()
        p.scatter_(2, axis[..., None], (side * half[axis])[..., None])
        return p

    model = surface(M)
    model_kps = model[:, torch.randperm(M, generator=g)[:K]]
    R = roma.random_rotmat(B, generator=g, dtype=torch.float64)
    t = torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64).expand(B, 3)
    scene = transform_points(R, t, surface(N)) + 0.001 * torch.randn(B, N, 3, generator=g,
                                                                     dtype=torch.float64)
    kps = transform_points(R, t, model_kps) + 0.002 * torch.randn(B, K, 3, generator=g,
                                                                 dtype=torch.float64)
    kps[:, :2] += 0.05
    offsets = kps[:, None] - scene[:, :, None] + 0.005 * torch.randn(B, N, K, 3, generator=g,
                                                                     dtype=torch.float64)
    conf = torch.softmax(torch.randn(B, N, K, generator=g, dtype=torch.float64), dim=1)
    cast = lambda x: x.to(dtype=dtype, device=device)  # noqa: E731
    return dict(points=cast(scene), offsets=cast(offsets), conf=cast(conf),
                model_kps=cast(model_kps), model_points=cast(model))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16], metavar="B")
    p.add_argument("--n-scene", type=int, default=500, help="scene points per object (N)")
    p.add_argument("--n-model", type=int, nargs="+", default=[500, 1000, 2000], metavar="M",
                   help="model points per object")
    p.add_argument("--keypoints", type=int, default=9, help="K (solver bank size C(K,3))")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--backend", choices=["auto", "cdist", "kdtree"], default="auto",
                   help="nearest-neighbour search of the residual step (auto: kdtree on CPU)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--backward", action="store_true",
                   help="also time a backward pass through estimate_pose")
    args = p.parse_args(argv)

    from rede import doe
    if args.threads:
        torch.set_num_threads(args.threads)
    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    K = args.keypoints
    print(f"device {device}, {args.dtype}, {torch.get_num_threads()} threads, K={K} "
          f"(C={doe.n_candidates(K)} candidates), N={args.n_scene} scene points, "
          f"residual backend {args.backend}, "
          f"median of {args.repeats}")
    head = (f"{'B':>3} {'M':>5} | {'total ms':>9} {'ms/obj':>8} | {'keypts':>7} {'bank':>7} "
            f"{'resid':>8} {'aggr':>7}  (ms per call)")
    if args.backward:
        head += f" | {'fwd+bwd ms/obj':>14}"
    print(head)
    print("-" * len(head))
    for B in args.batch_sizes:
        for M in args.n_model:
            x = _inputs(B, args.n_scene, M, K, dtype, device)
            with torch.no_grad():
                total, _ = timed(lambda: doe.estimate_pose(**x, residual_backend=args.backend),
                                  device, args.repeats)
                t_kp, kps = timed(lambda: doe.aggregate_keypoints(
                    x["points"], x["offsets"], x["conf"]), device, args.repeats)
                t_bank, (Rc, tc) = timed(lambda: doe.solver_bank(x["model_kps"], kps),
                                          device, args.repeats)
                t_res, res = timed(lambda: doe.candidate_residuals(
                    Rc, tc, x["model_points"], x["points"], backend=args.backend), device,
                    args.repeats)
                t_agg, _ = timed(lambda: doe.aggregate_poses(Rc, tc, res, doe.DEFAULT_TEMPERATURE),
                                  device, args.repeats)
            line = (f"{B:>3} {M:>5} | {total:>9.1f} {total / B:>8.2f} | {t_kp:>7.2f} "
                    f"{t_bank:>7.2f} {t_res:>8.1f} {t_agg:>7.2f}")
            if args.backward:
                off = x["offsets"].clone().requires_grad_(True)

                def fwd_bwd():
                    est = doe.estimate_pose(**{**x, "offsets": off}, residual_backend=args.backend)
                    (est.R.sum() + est.t.sum()).backward()
                t_fb, _ = timed(fwd_bwd, device, args.repeats)
                line += f" | {t_fb / B:>14.2f}"
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
