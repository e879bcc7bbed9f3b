"""Compiled memory of a RAFT-family forward with the stored correlation pyramid ("reg")
next to the on-the-fly lookups ("alt", RAFT-Stereo's ``--corr_implementation alt``).

    python benchmarks/correlation_memory.py                        # 1984x2880, 4 iterations
    python benchmarks/correlation_memory.py --model raft_stereo --size 992 1440

Compiles only (nothing runs): XLA's memory plan of the test-mode forward, batch 1, float32,
on the default device: the temporary buffers (activations, the correlation pyramid) and
the arguments (weights, images). Full-resolution Middlebury is 1984x2880.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from selective_jax.models import get_model_spec


def compiled_memory(name: str, implementation: str, height: int, width: int, iters: int) -> tuple[float, float, float]:
    spec = get_model_spec(name)
    config = spec.config(corr_implementation=implementation)
    model = spec.build(config)
    variables = spec.variable_shapes(config)
    image = jax.ShapeDtypeStruct((1, height, width, 3), jnp.float32)
    start = time.perf_counter()
    compiled = jax.jit(lambda v, a, b: model.apply(v, a, b, iters=iters, test_mode=True)).lower(variables, image, image).compile()
    seconds = time.perf_counter() - start
    memory = compiled.memory_analysis()
    return memory.temp_size_in_bytes / 2**30, memory.argument_size_in_bytes / 2**30, seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="selective_raft")
    parser.add_argument("--size", type=int, nargs=2, default=(1984, 2880), metavar=("H", "W"))
    parser.add_argument("--iters", type=int, default=4)
    args = parser.parse_args(argv)
    device = jax.devices()[0]
    print(f"{args.model}, {args.size[0]}x{args.size[1]}, {args.iters} iterations, float32, test mode, batch 1, "
          f"on {device.platform} ({device.device_kind}), jax {jax.__version__}")
    for implementation in ("reg", "alt"):
        temp, arguments, seconds = compiled_memory(args.model, implementation, *args.size, args.iters)
        print(f"{implementation}: temporaries {temp:6.2f} GiB, arguments {arguments:5.2f} GiB (compiled in {seconds:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
