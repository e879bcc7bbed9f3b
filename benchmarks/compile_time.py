"""Compile time of the test-mode forward for several iteration counts.

    python benchmarks/compile_time.py --model selective_raft --size 384 512 --iters 4 32

The refinement loop is a scan, so compile time should barely depend on the count.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from selective_jax.models import get_model_spec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="selective_raft")
    parser.add_argument("--size", nargs=2, type=int, default=[384, 512])
    parser.add_argument("--iters", nargs="+", type=int, default=[4, 32])
    args = parser.parse_args()
    spec = get_model_spec(args.model)
    config = spec.config()
    model = spec.build(config)
    variables = spec.variable_shapes(config)
    image = jax.ShapeDtypeStruct((1, *args.size, 3), jnp.float32)
    for iters in args.iters:
        forward = jax.jit(lambda v, a, b, n=iters: model.apply(v, a, b, iters=n, test_mode=True))
        start = time.perf_counter()
        lowered = forward.lower(variables, image, image)
        lowered_s = time.perf_counter() - start
        start = time.perf_counter()
        lowered.compile()
        compile_s = time.perf_counter() - start
        print(f"{args.model} {args.size[0]}x{args.size[1]} iters={iters}: trace+lower {lowered_s:.1f} s, "
              f"compile {compile_s:.1f} s, HLO {len(lowered.as_text()):,} chars on {jax.devices()[0].platform}")


if __name__ == "__main__":
    main()
