"""Throughput of the grain training pipeline from the synthetic source, in pairs per second.

    python benchmarks/data_throughput.py [--workers 2] [--crop 320 720] [--size 400 800]

Two sources are timed: ``synthetic`` renders every pair in the workers (generation +
augmentation + batching), ``cached`` serves a few pre-rendered pairs from memory, which
leaves the augmentation and batching cost alone (what reading fast storage would approach).
The CPU time per pair of generation and augmentation, in this process, is printed too: it
does not depend on what else runs on the machine, unlike the wall-clock rates.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from selective_jax.data.augment import AugmentConfig, augment_dense, augment_sparse
from selective_jax.data.pipeline import make_train_iterator
from selective_jax.data.synthetic import SyntheticStereo


class CachedSource:
    """Pre-rendered samples served from memory, repeated to ``size`` records."""

    def __init__(self, samples: list[dict], size: int):
        self.samples = samples
        self.size = size

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index: int) -> dict:
        return self.samples[int(index) % len(self.samples)]


def pairs_per_second(source, args) -> float:
    iterator = make_train_iterator(source, batch_size=args.batch_size, crop_size=tuple(args.crop), augment=args.augment,
                                   seed=0, worker_count=args.workers, shard_index=0, shard_count=1,
                                   worker_buffer_size=2)
    for _ in range(args.warmup):  # worker start-up and first batches
        next(iterator)
    start = time.perf_counter()
    for _ in range(args.batches):
        next(iterator)
    return args.batches * args.batch_size / (time.perf_counter() - start)


def cpu_ms_per_pair(function, count: int) -> float:
    start = time.process_time()
    for i in range(count):
        function(i)
    return 1000 * (time.process_time() - start) / count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--crop", type=int, nargs=2, default=[320, 720])
    parser.add_argument("--size", type=int, nargs=2, default=[400, 800], help="synthetic pair height width")
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=12)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--augment", default="dense", choices=["dense", "sparse"])
    args = parser.parse_args()
    height, width = args.size
    synthetic = SyntheticStereo(10_000, height, width, seed=0)
    cached = CachedSource([synthetic[i] for i in range(8)], 10_000)
    print(f"{args.workers} workers, {height}x{width} pairs, {args.crop[0]}x{args.crop[1]} crops, "
          f"batch {args.batch_size}, {args.augment} augmentation")
    augment = augment_dense if args.augment == "dense" else augment_sparse
    config = AugmentConfig(crop_size=tuple(args.crop))
    rng = np.random.default_rng(0)
    print(f"CPU per pair: generation {cpu_ms_per_pair(lambda i: synthetic[100 + i], 8):.0f} ms, "
          f"augmentation {cpu_ms_per_pair(lambda i: augment(cached[i], rng, config), 16):.0f} ms")
    for label, source in (("synthetic", synthetic), ("cached", cached)):
        print(f"{label:>9}: {pairs_per_second(source, args):6.1f} pairs/s")


if __name__ == "__main__":
    main()
