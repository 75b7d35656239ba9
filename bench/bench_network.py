"""Time the REDE network (``rede.network.REDENet``) alone and followed by the DOE pose solver.

For each preset and batch size B it feeds random crops (S x S), N points and K = 9 keypoints,
and reports, per object: inference milliseconds of the forward pass, of forward + DOE
(``rede.doe.estimate_pose``, M model points), and of one training step (forward + backward of
the offset loss, without the confidence head, as training's offset-only steps run it),
plus forward GFLOP per object (``torch.utils.flop_counter``) and parameter
counts.  Times are the median and the minimum over repeats after a warm-up (the minimum is
the less noisy figure on a shared CPU).

Target (issue: REDE network): light preset, B = 16, N = 500, S = 128, forward + DOE well under
25 ms per object on the 2-core CPU.

    python bench/bench_network.py --presets light resnet18 --batch-sizes 1 16 --threads 0 2

The training recipe's sizes (the ceiling of ``bench/bench_train.py``'s samples/s: the
network's forward and backward alone, without data, loss or optimiser):

    python bench/bench_network.py --batch-sizes 16 --n-points 256 --crop 96 --threads 1 2 --amp
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device, repeats: int) -> tuple[float, float]:
    fn()                                          # warm-up
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, min(times) * 1e3


def _inputs(B, N, S, M, K, n_objects, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randn(B, 3, S, S, generator=g)
    points = torch.randn(B, N, 3, generator=g) * 0.04 + torch.tensor([0.0, 0.0, 0.7])
    choose = torch.randint(0, S * S, (B, N), generator=g)
    obj = torch.randint(0, n_objects, (B,), generator=g)
    model_points = torch.randn(B, M, 3, generator=g) * 0.04
    model_kps = model_points[:, :K].clone()
    return [x.to(device) for x in (rgb, points, choose, obj, model_points, model_kps)]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["light"])
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 16])
    p.add_argument("--n-points", type=int, default=500)
    p.add_argument("--crop", type=int, default=128)
    p.add_argument("--n-model", type=int, default=500, help="model points for the DOE")
    p.add_argument("--n-objects", type=int, default=21)
    p.add_argument("--threads", nargs="+", type=int, default=[0],
                   help="torch intra-op threads to try (0 = the default)")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--no-train", action="store_true", help="skip the training-step timing")
    p.add_argument("--amp", action="store_true",
                   help="also time the training step under bf16 autocast (rede train --amp)")
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)

    from torch.utils.flop_counter import FlopCounterMode

    from rede.network import NetworkConfig, REDENet, count_parameters
    try:
        from rede.doe import estimate_pose
    except ImportError:                         # DOE not available: network only
        estimate_pose = None

    device = torch.device(args.device)
    default_threads = torch.get_num_threads()
    K = 9
    for preset in args.presets:
        torch.manual_seed(0)
        net = REDENet(NetworkConfig(preset=preset, n_objects=args.n_objects,
                                    num_keypoints=K)).to(device)
        n_par = count_parameters(net)
        print(f"preset {preset}: {n_par / 1e6:.2f} M parameters "
              f"({n_par * 4 / 2 ** 20:.1f} MiB float32)")
        for threads in args.threads:
            torch.set_num_threads(threads or default_threads)
            for B in args.batch_sizes:
                rgb, pts, choose, obj, mp, mk = _inputs(B, args.n_points, args.crop, args.n_model,
                                                        K, args.n_objects, device)
                net.eval()
                with torch.inference_mode():
                    with FlopCounterMode(display=False) as fc:
                        net(rgb, pts, choose, obj)
                    fwd = _timed(lambda: net(rgb, pts, choose, obj), device, args.repeats)

                    def fwd_doe():
                        out = net(rgb, pts, choose, obj)
                        return estimate_pose(pts, out["offsets"], out["conf"], mk, mp)
                    both = _timed(fwd_doe, device, args.repeats) if estimate_pose else None
                line = (f"  threads {torch.get_num_threads()} B {B:3d}: "
                        f"{fc.get_total_flops() / B / 1e9:.3f} GFLOP/obj | forward "
                        f"{fwd[0] / B:7.2f} ms/obj (min {fwd[1] / B:6.2f})")
                if both:
                    line += f" | forward+DOE {both[0] / B:7.2f} ms/obj (min {both[1] / B:6.2f})"
                if not args.no_train:
                    net.train()
                    target = torch.zeros(B, args.n_points, K, 3, device=device)

                    def step(amp=False):
                        # as training's offset-only steps: the confidence head skipped
                        net.zero_grad(set_to_none=True)
                        with torch.autocast(device.type, torch.bfloat16, enabled=amp):
                            out = net(rgb, pts, choose, obj, with_conf=False)
                        torch.nn.functional.smooth_l1_loss(out["offsets"].float(),
                                                           target).backward()
                    tr = _timed(step, device, max(3, args.repeats // 2))
                    line += f" | train step {tr[0] / B:7.2f} ms/obj (min {tr[1] / B:6.2f})"
                    if args.amp:
                        tr = _timed(lambda: step(True), device, max(3, args.repeats // 2))
                        line += f", bf16 {tr[0] / B:7.2f} (min {tr[1] / B:6.2f})"
                print(line, flush=True)
    torch.set_num_threads(default_threads)


if __name__ == "__main__":
    main()
