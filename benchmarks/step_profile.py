"""Where one training step's time goes, module by module, forward and backward, on CPU.

    python benchmarks/step_profile.py --model selective_raft --iters 22      # about 6 min, 2 cores
    python benchmarks/step_profile.py --model selective_igev --depth 6 --only gru04

Compiles the default training step (as train.py does: memory scheduler, unrolled
iterations on CPU) at --size with batch 1, runs one untimed step, then one step under
``jax.profiler`` while a thread samples the process's CPU time every few milliseconds
(per-thread ``/proc/self/task/*/schedstat``, Linux). Each 5 ms of the traced step is
shared among the XLA thunks that ran in it, named by their HLO ``op_name``: the module path
(``jvp(...)`` the forward, ``transpose(jvp(...))`` the backward) cut at --depth. Matrix
products run asynchronously on XLA:CPU, so their thunks end before their work does; time
no thunk covers is put to the one dispatched last ("(after) ..."). Beside each module's
wall seconds, "idle" is the core-seconds the process left unused meanwhile (cores x time -
CPU time): single-threaded work shows as idle near its wall time.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import glob
import os
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

WINDOW_NS = 5_000_000
SAMPLE_S = 0.004
NOT_THUNKS = ("ThunkExecutor", "SlinkyThreadPool", "ThreadpoolListener", "end: ")


def sample_cpu_time(samples: list, stop: threading.Event) -> None:
    """Append (wall ns, the process's CPU ns but this thread's) until ``stop``."""
    me = threading.get_native_id()
    files = [os.open(f"/proc/self/task/{task}/schedstat", os.O_RDONLY)
             for task in os.listdir("/proc/self/task") if int(task) != me]
    try:
        while not stop.is_set():
            samples.append((time.time_ns(), sum(int(os.pread(f, 64, 0).split()[0]) for f in files)))
            time.sleep(SAMPLE_S)
    finally:
        for f in files:
            os.close(f)


def module_path(op_name: str, depth: int) -> str:
    path = re.sub(r"^jit\([^)]*\)/", "", op_name)
    path = re.sub(r"/(while/body/)?closed_call", "", path)
    return "/".join(path.split("/")[:depth])


def cpu_ns_at(samples, at: int) -> float:
    """The sampled CPU time at wall time ``at``, interpolated."""
    i = bisect.bisect_left(samples, (at,))
    if i <= 0 or i >= len(samples):
        return samples[min(max(i, 0), len(samples) - 1)][1]
    (t0, c0), (t1, c1) = samples[i - 1], samples[i]
    return c0 + (c1 - c0) * (at - t0) / (t1 - t0)


def attribute(thunks, samples, start_ns, end_ns, names, depth, cores):
    """Wall seconds and idle core-seconds per module path over [start_ns, end_ns)."""

    def path(thunk):
        return module_path(names.get(thunk, thunk), depth)

    wall, idle = collections.Counter(), collections.Counter()
    active, upcoming = [], 0
    for window in range(start_ns, end_ns, WINDOW_NS):
        stop = min(window + WINDOW_NS, end_ns)
        while upcoming < len(thunks) and thunks[upcoming][0] < stop:
            active.append(thunks[upcoming])
            upcoming += 1
        active = [t for t in active if t[1] > window]
        overlap = collections.Counter()
        for begin, end, thunk in active:
            overlap[path(thunk)] += min(end, stop) - max(begin, window)
        covered = sum(overlap.values())
        if covered < (stop - window) / 2:
            last = thunks[upcoming - 1][2] if upcoming else "none"
            overlap["(after) " + path(last)] += (stop - window) / 2 - covered
            covered = sum(overlap.values())
        unused = cores * (stop - window) - (cpu_ns_at(samples, stop) - cpu_ns_at(samples, window))
        for key, share in overlap.items():
            wall[key] += (stop - window) * share / covered / 1e9
            idle[key] += unused * share / covered / 1e9
    return wall, idle


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="selective_raft")
    parser.add_argument("--iters", type=int, default=22)
    parser.add_argument("--size", type=int, nargs=2, default=(320, 736), metavar=("H", "W"))
    parser.add_argument("--depth", type=int, default=4, help="module path components to group by")
    parser.add_argument("--only", default="", help="list only the modules whose path contains this")
    parser.add_argument("--top", type=int, default=30)
    args = parser.parse_args(argv)
    if not Path("/proc/self/task").is_dir():
        parser.error("needs Linux's /proc/self/task (the CPU-time sampler)")

    from selective_jax.inference import prefer_memory_scheduler
    from selective_jax.training.host_memory import run_training_on_jemalloc

    run_training_on_jemalloc()  # as train.py does: on the CPU, this process again on jemalloc where installed
    prefer_memory_scheduler()  # as train.py does, before JAX starts its backend
    import jax
    import numpy as np
    from jax.profiler import ProfileData

    from selective_jax.models import get_model_spec
    from selective_jax.training import trainer as trainer_lib

    spec = get_model_spec(args.model)
    config = spec.config()
    schedule = trainer_lib.onecycle_schedule(2e-4, 1000)
    trainer = trainer_lib.Trainer(spec, config, args.iters, schedule)
    state = trainer.replicate(trainer_lib.create_train_state(trainer.model, spec.init(config), trainer_lib.make_optimizer(schedule)))
    rng = np.random.default_rng(0)
    left = rng.uniform(0, 255, (1, *args.size, 3)).astype(np.float32)
    batch = trainer.global_batch({"left": left, "right": np.roll(left, -8, axis=2),
                                  "disp": np.full(left.shape[:3], 8.0, np.float32), "valid": np.ones(left.shape[:3], np.float32)})
    start = time.perf_counter()
    step = trainer.compile_step(state, batch)
    print(f"compile {time.perf_counter() - start:.1f} s", flush=True)
    names = dict(re.findall(r"%([\w.\-]+) = [^\n]*?op_name=\"([^\"]+)\"", step.as_text()))
    state, metrics = step(state, batch)
    jax.block_until_ready(metrics)

    samples, stop = [], threading.Event()
    sampler = threading.Thread(target=sample_cpu_time, args=(samples, stop))
    sampler.start()
    time.sleep(0.1)
    with tempfile.TemporaryDirectory() as trace_dir:
        options = jax.profiler.ProfileOptions()
        options.python_tracer_level = 0  # else the sampler's own calls are most of the trace
        jax.profiler.start_trace(trace_dir, profiler_options=options)
        start_ns = time.time_ns()
        state, metrics = step(state, batch)
        jax.block_until_ready(metrics)
        end_ns = time.time_ns()
        jax.profiler.stop_trace()
        stop.set()
        sampler.join()
        profile = ProfileData.from_file(glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True)[-1])

    lines = [line for plane in profile.planes for line in plane.lines]
    # The trace's clock starts with the trace: align it on the step's dispatch.
    dispatched = min(e.start_ns for line in lines if line.name == "python" for e in line.events
                     if e.name.startswith("PjitFunction"))
    thunks = sorted(
        (int(e.start_ns - dispatched + start_ns), int(e.end_ns - dispatched + start_ns), e.name)
        for line in lines if "XLAEigen" in line.name for e in line.events if not e.name.startswith(NOT_THUNKS)
    )
    cores = len(os.sched_getaffinity(0))
    wall, idle = attribute(thunks, samples, start_ns, end_ns, names, args.depth, cores)
    step_s = (end_ns - start_ns) / 1e9
    cpu_s = (cpu_ns_at(samples, end_ns) - cpu_ns_at(samples, start_ns)) / 1e9
    print(f"{args.model}, {args.iters} iterations, {args.size[0]}x{args.size[1]}, batch 1: step {step_s:.2f} s traced, "
          f"{len(thunks)} thunks, {cpu_s:.1f} CPU-s on {cores} cores, {sum(idle.values()):.2f} idle core-s")
    print(f"{'wall s':>8} {'idle':>6}  module")
    listed = [(key, seconds) for key, seconds in wall.most_common() if args.only in key]
    for key, seconds in listed[:args.top]:
        print(f"{seconds:8.2f} {idle[key]:6.2f}  {key}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
