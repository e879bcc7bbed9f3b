"""Training-step speed and peak host memory, per model, with and without remat.

    python benchmarks/train_speed.py --size 320 736 --batch 2 --iters 22 --steps 2
    python benchmarks/train_speed.py --batch 1 --remat off --warmup 0 --steps 1  # CPU

--unroll auto (the default configuration) unrolls the iterations on CPU, where the rolled
scan's step is slower (convolution gradients inside loops, jax-ml/jax#12868; 1.5x with the
per-tap kernel gradients); --unroll off measures the rolled scan, on for unrolled everywhere.

Each configuration runs in its own process so that its peak resident memory (from
getrusage) is its own. Beside it, "XLA plan" is the compiled step's own figure
(arguments + outputs + temporaries - donated aliases, from memory_analysis), known
before the step runs: a configuration that does not fit still gets it. Speed is
steps per second after compilation and --warmup untimed steps, and a ratio against the
first configuration that ran in the same invocation.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
from selective_jax.inference import prefer_memory_scheduler
from selective_jax.training.host_memory import run_training_on_jemalloc
run_training_on_jemalloc()  # as train.py does: on the CPU, this process again on jemalloc where installed
prefer_memory_scheduler()  # as train.py does, before JAX starts its backend
import jax, jax.numpy as jnp, numpy as np
from selective_jax.training import trainer as trainer_lib
from selective_jax.models import get_model_spec
model, remat, unroll, h, w, batch, iters, warmup, steps = sys.argv[1:10]
spec = get_model_spec(model)
config = spec.config(remat=remat == "1", unroll_iterations={"auto": None, "on": True, "off": False}[unroll])
schedule = trainer_lib.onecycle_schedule(2e-4, 1000)
trainer = trainer_lib.Trainer(spec, config, int(iters), schedule)
size = spec.size_multiple(config) * 2
image = jnp.zeros((1, size, size, 3))
variables = jax.jit(lambda: trainer.model.init(jax.random.PRNGKey(0), image, image, iters=1, test_mode=True))()
state = trainer.replicate(trainer_lib.create_train_state(trainer.model, variables, trainer_lib.make_optimizer(schedule)))
rng = np.random.default_rng(0)
left = rng.uniform(0, 255, (int(batch), int(h), int(w), 3)).astype(np.float32)
batch_arrays = {"left": left, "right": np.roll(left, -8, axis=2),
                "disp": np.full(left.shape[:3], 8.0, np.float32), "valid": np.ones(left.shape[:3], np.float32)}
global_batch = trainer.global_batch(batch_arrays)
start = time.perf_counter()
compiled = trainer.compile_step(state, global_batch)  # as train.py compiles it
compile_s = time.perf_counter() - start
memory = compiled.memory_analysis()
planned_gib = (memory.temp_size_in_bytes + memory.argument_size_in_bytes + memory.output_size_in_bytes
               - memory.alias_size_in_bytes) / 2**30 if memory is not None else float("nan")
figures = {"compile_s": compile_s, "planned_gib": planned_gib, "device": str(jax.devices()[0].platform)}
try:
    for _ in range(int(warmup)):
        state, metrics = compiled(state, global_batch)
    jax.block_until_ready(state)
    start = time.perf_counter()
    for _ in range(int(steps)):
        state, metrics = compiled(state, global_batch)
    jax.block_until_ready(metrics)
    figures["step_s"] = (time.perf_counter() - start) / int(steps)
except Exception as error:  # XlaRuntimeError: RESOURCE_EXHAUSTED when the plan does not fit
    figures["error"] = str(error).splitlines()[0][:160]
figures["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
print(json.dumps(figures))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", default=["selective_raft", "selective_igev"])
    parser.add_argument("--size", nargs=2, type=int, default=[320, 736])
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--iters", type=int, default=22)
    parser.add_argument("--steps", type=int, default=2, help="timed steps")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps after compilation")
    parser.add_argument("--remat", choices=("both", "off", "on"), default="both")
    parser.add_argument("--unroll", choices=("auto", "on", "off"), default="auto",
                        help="unroll the iterations: the default configuration's choice (on CPU), always, never")
    args = parser.parse_args()
    baseline = None
    print(f"{'model':<16} {'remat':<6} {'s/step':>9} {'steps/s':>9} {'ratio':>7} {'compile s':>10} "
          f"{'XLA plan GiB':>13} {'peak RSS GiB':>13}")
    for model in args.models:
        for remat in {"both": (False, True), "off": (False,), "on": (True,)}[args.remat]:
            command = [sys.executable, "-c", CHILD, model, str(int(remat)), args.unroll,
                       *map(str, args.size), str(args.batch), str(args.iters),
                       str(args.warmup), str(args.steps)]
            result = subprocess.run(command, capture_output=True, text=True)
            if result.returncode:
                print(f"{model:<16} {str(remat):<6} failed: {result.stderr.strip().splitlines()[-1]}")
                continue
            figures = json.loads(result.stdout.strip().splitlines()[-1])
            memory = f"{figures['compile_s']:10.1f} {figures['planned_gib']:13.2f} {figures['peak_rss_gib']:13.2f}"
            if "error" in figures:
                print(f"{model:<16} {str(remat):<6} {'did not run':>27} {memory}  {figures['error']}")
                continue
            rate = 1.0 / figures["step_s"]
            baseline = baseline or rate
            print(f"{model:<16} {str(remat):<6} {figures['step_s']:9.2f} {rate:9.4f} {rate / baseline:7.2f} {memory}",
                  flush=True)

if __name__ == "__main__":
    main()
