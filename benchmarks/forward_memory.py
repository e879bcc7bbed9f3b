"""Compiled memory of a test-mode forward, and for the RAFT family the stored correlation
pyramid ("reg") beside the on-the-fly lookups ("alt", RAFT-Stereo's ``--corr_implementation alt``).

    python benchmarks/forward_memory.py                    # both models, 1984x2880, 4 iterations
    python benchmarks/forward_memory.py --xla-default-scheduler   # XLA:CPU's own scheduler
    python benchmarks/forward_memory.py --models raft_stereo --size 992 1440

As the command-line tools do, it asks XLA:CPU for its memory-minimising scheduler
(``inference.prefer_memory_scheduler``) unless ``--xla-default-scheduler``.

Compiles only (nothing runs, so a loaded machine gives the same figures): XLA's memory
plan of the forward, batch 1, float32, on the default device: the temporary buffers
(activations, cost volumes) and the arguments (weights, images). Full-resolution
Middlebury is 1984x2880, where the IGEV family runs with max_disp 768.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp

from selective_jax.inference import prefer_memory_scheduler
from selective_jax.models import get_model_spec

FULL_RESOLUTION_MAX_DISP = 768


def compiled_memory(name: str, overrides: dict, height: int, width: int, iters: int):
    spec = get_model_spec(name)
    config = spec.config(**overrides)
    model = spec.build(config)
    variables = spec.variable_shapes(config)
    image = jax.ShapeDtypeStruct((1, height, width, 3), jnp.float32)
    start = time.perf_counter()
    lowered = jax.jit(lambda v, a, b: model.apply(v, a, b, iters=iters, test_mode=True)).lower(variables, image, image)
    memory = lowered.compile().memory_analysis()
    return memory.temp_size_in_bytes / 2**30, memory.argument_size_in_bytes / 2**30, time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["selective_raft", "selective_igev"])
    parser.add_argument("--size", type=int, nargs=2, default=(1984, 2880), metavar=("H", "W"))
    parser.add_argument("--iters", type=int, default=4)
    parser.add_argument("--max-disp", type=int, default=FULL_RESOLUTION_MAX_DISP, help="the IGEV family's")
    parser.add_argument("--xla-default-scheduler", action="store_true", help="leave XLA's scheduler as it is")
    args = parser.parse_args(argv)
    if not args.xla_default_scheduler:
        prefer_memory_scheduler()
    device = jax.devices()[0]
    print(f"{args.size[0]}x{args.size[1]}, {args.iters} iterations, float32, test mode, batch 1, "
          f"on {device.platform} ({device.device_kind}), jax {jax.__version__}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    for name in args.models:
        is_igev = "max_disp" in get_model_spec(name).config().__dataclass_fields__
        base = {"max_disp": args.max_disp} if is_igev else {}
        variants = [("", base)] + ([] if is_igev else [("alt", {**base, "corr_implementation": "alt"})])
        for label, overrides in variants:
            temp, arguments, seconds = compiled_memory(name, overrides, *args.size, args.iters)
            print(f"{name:15s} {label:4s} temporaries {temp:6.2f} GiB, arguments {arguments:5.2f} GiB "
                  f"(compiled in {seconds:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
