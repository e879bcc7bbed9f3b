"""Compile time of the test-mode forward, or of the training step, for several iteration counts.

    python benchmarks/compile_time.py --model selective_raft --size 384 512 --iters 4 32
    python benchmarks/compile_time.py --model selective_raft --train --size 320 736 --iters 4 22

The refinement loop is a scan, so compile time should barely depend on the count. The
forward's scan is rolled; the training step's too unless --unroll (the default training
configuration on CPU unrolls, and compiles in a time that grows with the count; see
``IterativeConfig.unroll_iterations``). Nothing runs: the inputs are abstract shapes.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from selective_jax.models import get_model_spec


def lowered_forward(spec, config, size, iters):
    model = spec.build(config)
    image = jax.ShapeDtypeStruct((1, *size, 3), jnp.float32)
    forward = jax.jit(lambda v, a, b: model.apply(v, a, b, iters=iters, test_mode=True))
    return forward.lower(spec.variable_shapes(config), image, image)


def lowered_train_step(spec, config, size, iters):
    from selective_jax.training import trainer as trainer_lib

    schedule = trainer_lib.onecycle_schedule(2e-4, 1000)
    trainer = trainer_lib.Trainer(spec, config, iters, schedule)
    state = jax.eval_shape(
        lambda variables: trainer_lib.create_train_state(trainer.model, variables, trainer_lib.make_optimizer(schedule)),
        spec.variable_shapes(config),
    )
    pixels = jax.ShapeDtypeStruct((1, *size), jnp.float32)
    image = jax.ShapeDtypeStruct((1, *size, 3), jnp.float32)
    batch = {"left": image, "right": image, "disp": pixels, "valid": pixels}
    return trainer.step.lower(state, batch)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="selective_raft")
    parser.add_argument("--size", nargs=2, type=int, default=[384, 512])
    parser.add_argument("--iters", nargs="+", type=int, default=[4, 32])
    parser.add_argument("--train", action="store_true", help="the training step (batch 1) instead of the forward")
    parser.add_argument("--unroll", action="store_true", help="the training step's iterations unrolled")
    args = parser.parse_args()
    spec = get_model_spec(args.model)
    config = spec.config(unroll_iterations=args.unroll) if args.train else spec.config()
    lower = lowered_train_step if args.train else lowered_forward
    what = f"training step ({'unrolled' if args.unroll else 'rolled'})" if args.train else "forward (rolled)"
    for iters in args.iters:
        start = time.perf_counter()
        lowered = lower(spec, config, args.size, iters)
        lowered_s = time.perf_counter() - start
        start = time.perf_counter()
        lowered.compile()
        compile_s = time.perf_counter() - start
        print(f"{args.model} {what} {args.size[0]}x{args.size[1]} iters={iters}: trace+lower {lowered_s:.1f} s, "
              f"compile {compile_s:.1f} s, HLO {len(lowered.as_text()):,} chars on {jax.devices()[0].platform}")


if __name__ == "__main__":
    main()
