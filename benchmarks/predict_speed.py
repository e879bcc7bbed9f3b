"""Time per stereo pair at the Motorcycle size, float32 against bfloat16, after compilation.

    python benchmarks/predict_speed.py --model selective_raft --iters 32

The pair is scikit-image's Middlebury 2014 Motorcycle (500x741, padded to 512x768). A
pair's time is what a user of ``Predictor.predict`` waits for: padding, the copy to the
device, the forward pass, the copy back and the crop. The first call (compilation and
one run) is reported on its own and left out of the per-pair figures. Without
``--checkpoint`` the weights are the random demo weights (``--make-demo-checkpoint``),
which take exactly as long as trained ones.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from selective_jax.inference import padding_for
from selective_jax.predict import example_pairs, load_predictor, make_demo_checkpoint


def time_precision(checkpoint: str, model: str, precision: str, iters: int, repeats: int, batch_size: int,
                   left: np.ndarray, right: np.ndarray) -> dict:
    predictor = load_predictor(checkpoint, model, iters=iters, precision=precision)
    left_batch = np.stack([left] * batch_size)
    right_batch = np.stack([right] * batch_size)
    start = time.perf_counter()
    predictor.predict(left_batch, right_batch)
    first = time.perf_counter() - start
    per_pair = []
    for _ in range(repeats):
        start = time.perf_counter()
        predictor.predict(left_batch, right_batch)
        per_pair.append((time.perf_counter() - start) / batch_size)
    return {"first": first, "median": statistics.median(per_pair), "min": min(per_pair)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="selective_raft")
    parser.add_argument("--checkpoint", help="default: the random demo weights for --model")
    parser.add_argument("--iters", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per precision after the first")
    parser.add_argument("--batch-size", type=int, default=1)
    args = parser.parse_args(argv)

    (pair,) = example_pairs("motorcycle")
    height, width = pair.left.shape[:2]
    padding = padding_for(height, width)
    padded = (height + padding.top + padding.bottom, width + padding.left + padding.right)
    device = jax.devices()[0]
    print(f"{args.model}, {args.iters} iterations, batch {args.batch_size}, {height}x{width} -> "
          f"{padded[0]}x{padded[1]}, on {device.platform} ({device.device_kind}), jax {jax.__version__}")
    with tempfile.TemporaryDirectory() as folder:
        checkpoint = args.checkpoint or str(make_demo_checkpoint(Path(folder) / "demo.msgpack", args.model))
        results = {
            precision: time_precision(checkpoint, args.model, precision, args.iters, args.repeats,
                                      args.batch_size, pair.left, pair.right)
            for precision in ("float32", "bfloat16")
        }
    print(f"{'precision':<10} {'compile + first (s)':>20} {'median s/pair':>14} {'min s/pair':>11}")
    for precision, r in results.items():
        print(f"{precision:<10} {r['first']:20.2f} {r['median']:14.3f} {r['min']:11.3f}")
    ratio = results["float32"]["median"] / results["bfloat16"]["median"]
    print(f"float32 / bfloat16 time per pair: {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
