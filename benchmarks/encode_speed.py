"""Frozen-encoder speed: EfficientNet-Lite0 as the package runs it against duetwm's encoder (batch norms
folded into the convolutions, channels-last layout), on the same images, in one run.

Prints ms per image at a cache-encoding batch (``--batch``, default 40) and at a planning step's two
images, the speed-up of each, and the largest feature difference relative to the features' scale.
Usage: ``python benchmarks/encode_speed.py [--image-size 128 --block 10 --batch 40 --repeats 10 --json]``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import time

import torch

from duetwm.encoders.build import build_encoder
from duetwm.encoders.config import EncoderConfig
from duetwm.encoders.efficientnet import _packages, _truncate


def package_network(image_size: int, block: int):
    """The package's own network, stem and blocks 0..block, batch norms as it applies them."""
    EfficientNet, weights = _packages()
    with contextlib.redirect_stdout(io.StringIO()):
        net = EfficientNet.from_pretrained("efficientnet-lite0", weights_path=weights, image_size=image_size)
    net = _truncate(net, block).eval()

    def forward(x):
        x = net._swish(net._bn0(net._conv_stem(x)))
        for blk in net._blocks:
            x = blk(x)
        return x.flatten(2).transpose(1, 2)

    return forward


def best_seconds(fn, x, repeats: int) -> float:
    with torch.no_grad():
        fn(x)  # warm-up: oneDNN picks and caches its kernels
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            fn(x)
            best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--block", type=int, default=10)
    ap.add_argument("--batch", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()

    ours = build_encoder(EncoderConfig(name="efficientnet-lite0", image_size=args.image_size, block=args.block))
    theirs = package_network(args.image_size, args.block)
    gen = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (args.batch, 3, args.image_size, args.image_size), dtype=torch.uint8, generator=gen)
    x = ours.preprocess(images)
    with torch.no_grad():
        ref, z = theirs(x), ours._forward(x)
    out = {
        "threads": torch.get_num_threads(),
        "image_size": args.image_size,
        "block": args.block,
        "max_abs_diff_over_scale": float((z - ref).abs().max() / ref.abs().max()),
    }
    for name, n in (("batch", args.batch), ("planning_step", 2)):
        t_pkg = best_seconds(theirs, x[:n], args.repeats)
        t_ours = best_seconds(ours._forward, x[:n], args.repeats)
        out[name] = {
            "images": n,
            "package_ms_per_image": 1e3 * t_pkg / n,
            "duetwm_ms_per_image": 1e3 * t_ours / n,
            "speedup": t_pkg / t_ours,
        }
    if args.json:
        print(json.dumps(out))
        return
    print(f"EfficientNet-Lite0 block {args.block} at {args.image_size} px, {out['threads']} threads")
    for name in ("batch", "planning_step"):
        r = out[name]
        print(
            f"  {r['images']:>3} images: package {r['package_ms_per_image']:.2f} ms / image, duetwm "
            f"{r['duetwm_ms_per_image']:.2f} ms / image ({r['speedup']:.2f}x)"
        )
    print(f"  largest feature difference: {out['max_abs_diff_over_scale']:.1e} of the features' scale")


if __name__ == "__main__":
    main()
