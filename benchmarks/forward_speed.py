"""Forward time of Selective-IGEV next to Selective-RAFT, after compilation.

    python benchmarks/forward_speed.py            # 384x512, 32 iterations, float32

Both models in the same run, test mode (only the last prediction is upsampled), batch
1, random weights (they take as long as trained ones), on the default JAX device. The
first call (compilation and one run) is reported on its own; the figure is the median
of the timed calls after it, each ending with ``block_until_ready``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from selective_jax.models import get_model_spec

MODELS = ("selective_igev", "selective_raft")


def time_forward(name: str, height: int, width: int, iters: int, dtype: str, repeats: int) -> dict:
    spec = get_model_spec(name)
    config = spec.config(dtype=dtype)
    model = spec.build(config)
    rng = np.random.default_rng(0)
    image1 = jnp.asarray(rng.integers(0, 256, (1, height, width, 3)), jnp.float32)
    image2 = jnp.asarray(rng.integers(0, 256, (1, height, width, 3)), jnp.float32)
    small = jnp.zeros((1, spec.size_multiple(config) * 2, spec.size_multiple(config) * 2, 3))
    variables = jax.jit(lambda key: model.init(key, small, small, iters=1, test_mode=True))(jax.random.PRNGKey(0))
    forward = jax.jit(lambda v, a, b: model.apply(v, a, b, iters=iters, test_mode=True))
    start = time.perf_counter()
    jax.block_until_ready(forward(variables, image1, image2))
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(forward(variables, image1, image2))
        times.append(time.perf_counter() - start)
    return {"first": first, "median": statistics.median(times), "min": min(times)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, nargs=2, default=(384, 512), metavar=("H", "W"))
    parser.add_argument("--iters", type=int, default=32)
    parser.add_argument("--dtype", default="float32")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    height, width = args.size
    device = jax.devices()[0]
    print(f"{height}x{width}, {args.iters} iterations, {args.dtype}, test mode, batch 1, "
          f"on {device.platform} ({device.device_kind}), jax {jax.__version__}")
    for name in MODELS:
        result = time_forward(name, height, width, args.iters, args.dtype, args.repeats)
        print(f"{name:15s} {result['median']:7.2f} s per forward (min {result['min']:.2f} s; "
              f"first call with compilation {result['first']:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
