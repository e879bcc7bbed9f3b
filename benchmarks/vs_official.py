"""The port beside the official PyTorch code: forward, bfloat16, training step, full resolution.

    python benchmarks/vs_official.py --official PATH            # every row (about 50 min on 2 cores)
    python benchmarks/vs_official.py --official PATH --rows forward full --models selective_raft

PATH is a checkout of github.com/Windsrain/Selective-Stereo (its ``Selective-RAFT`` and
``Selective-IGEV`` folders). The official side needs ``torch`` and ``timm==0.5.4``
(``pip install --no-deps timm==0.5.4``); torchvision is not needed: a stand-in satisfies
timm's imports, and the ImageNet backbone is built without downloading its weights.

Rows, each for Selective-RAFT and Selective-IGEV, random weights and random images
(both take as long as trained ones), batch 1, both codes' default architecture:

* ``forward``: test-mode forward, --size (384x512), --iters (32), float32, median of
  --repeats timed calls after one untimed call (the port's compiles);
* ``bf16``: the same in bfloat16: ``torch.autocast('cpu', torch.bfloat16)`` against the
  port's ``dtype="bfloat16"`` (``--precision bfloat16``). On a CPU without bfloat16
  instructions (AVX512-BF16, AMX) torch's bfloat16 convolutions take a slow reference path
  (on an AVX2-only EPYC a 3x3 128 -> 128 conv at 96x128: 12.3 s against 30 ms in float32), and
  the official side runs for hours: ``--timeout`` cuts it off and the row gives a bound;
* ``train``: one training step at --train-size (320x736), 22 iterations: forward, sequence loss,
  backward, gradient clipping at 1.0, AdamW (the port: its jitted ``train_step``, in the
  default configuration), median of --repeats steps after two untimed ones: the steady state
  of a training run. The official step keeps taking fresh pages from the kernel until
  glibc's heap has settled (Selective-RAFT: 5.6 million page faults in its first step, 1.9
  million and 14 s of system time in its second, none from its fifth; its second step took
  78.8 s, its third 64.1 s). On glibc the port's step takes the same number in every step
  (XLA:CPU allocates each run's temporaries afresh), so its process, as ``train.py``, runs
  on jemalloc keeping freed pages where that is installed (``training/host_memory.py``);
* ``compile``: the port's compile time of the ``forward`` row's program (rolled iterations)
  at --iters against 4 iterations, in its first two columns (no official figure: PyTorch
  runs eagerly); the ratio is the goal's, at most 1.2x. One process compiles both, once
  untimed, then alternately --repeats times each (medians): in separate processes minutes
  apart the same program's ratio read 0.84-1.20x;
* ``full``: full-resolution Middlebury, --full-size (1984x2880), 4 iterations, IGEV max_disp 768, one
  timed forward after the port's compilation; for Selective-RAFT also the port with
  RAFT-Stereo's "alt" correlation (``corr_implementation="alt"``: correlations at the
  looked-up taps, no stored volume) beside the official default.

Every measurement runs in its own process, one after the other (``torch.set_num_threads``
and XLA both get the machine's cores), so that its peak resident memory (getrusage) is
its own; a failure (out of memory) is reported in its row, and so is a measurement cut off
after ``--timeout`` seconds (its time as a lower bound). Check ``uptime`` first: on a
loaded machine every time stretches, and only memory stays comparable. ``--rounds N``
alternates the two sides N times per row (official, port, official, port, ...): a row
then gives each side's median time and largest peak, and the median of the N rounds' time
ratios, each round's two processes minutes apart. On a shared VM whose speed moves between
hours (the 2-core VMs': whole forwards 30-60 %, one matrix product up to 3.7x), one round's
ratio can be off by as much. The ``steal %`` column is the CPU time the hypervisor gave to other
guests during the row (Linux's /proc/stat), a sign of such a neighbour.
"""

from __future__ import annotations

import argparse
import importlib.abc
import importlib.machinery
import json
import os
import resource
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures"
OFFICIAL_FOLDER = {"selective_raft": "Selective-RAFT", "selective_igev": "Selective-IGEV"}
ROWS = ("forward", "bf16", "train", "compile", "full")
TRAIN_ITERS, FULL_ITERS, FULL_MAX_DISP, COMPILE_BASE_ITERS = 22, 4, 768, 4
TRAIN_WARMUP_STEPS = 2  # untimed training steps before the timed ones (the official heap's warm-up)


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def random_pair(height: int, width: int, seed: int = 0):
    import numpy as np

    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (1, height, width, 3)).astype(np.float32)
    return left, np.roll(left, -8, axis=2).copy()


# ---- the official code ----------------------------------------------------------------


class _Stub(type):
    """Any attribute of a stand-in module or class is another stand-in class."""

    def __getattr__(cls, name):
        return _stand_in_attribute(name)


def _stand_in_attribute(name: str):
    if name.startswith("__"):  # __file__ and the like: absent, as inspect expects
        raise AttributeError(name)
    return _Stub(name, (), {})


class _TorchvisionStandIn(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``torchvision`` and its submodules as empty modules: timm 0.5.4 imports them at
    import time for datasets and transforms that the stereo networks never use."""

    def find_spec(self, fullname, path, target=None):
        if fullname == "torchvision" or fullname.startswith("torchvision."):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = types.ModuleType(spec.name)
        module.__path__ = []
        module.__getattr__ = _stand_in_attribute
        return module

    def exec_module(self, module):
        pass


def official_model(name: str, checkout: Path, max_disp: int | None):
    import torch

    sys.meta_path.insert(0, _TorchvisionStandIn())
    import timm

    create_model = timm.create_model
    timm.create_model = lambda *a, **k: create_model(*a, **{**k, "pretrained": False})
    sys.path.insert(0, str(checkout / OFFICIAL_FOLDER[name]))
    arch = dict(json.loads((FIXTURES / f"{name}.json").read_text())["meta"]["arch"])
    if max_disp is not None:
        arch["max_disp"] = max_disp
    args = argparse.Namespace(**arch)
    if name == "selective_raft":
        from core.raft import RAFT as Network
    else:
        from core.igev_stereo import IGEVStereo as Network
    torch.manual_seed(0)
    return Network(args)


def official_sequence_loss(predictions, target, gamma=0.9):
    """The official exponentially weighted L1 over the iterations (validity all ones)."""
    n = len(predictions)
    return sum(gamma ** (n - i - 1) * (p - target).abs().mean() for i, p in enumerate(predictions))


def run_official(name: str, row: str, checkout: Path, height: int, width: int, iters: int, repeats: int) -> dict:
    import torch

    torch.set_num_threads(os.cpu_count())
    model = official_model(name, checkout, FULL_MAX_DISP if row == "full" and name == "selective_igev" else None)
    left, right = (torch.from_numpy(a).permute(0, 3, 1, 2).contiguous() for a in random_pair(height, width))
    times = []
    if row == "train":
        model.train()
        model.freeze_bn()
        optimizer = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=1e-5, eps=1e-8)
        target = torch.full((1, 1, height, width), 8.0)
        untimed = TRAIN_WARMUP_STEPS
        for _ in range(untimed + repeats):
            start = time.perf_counter()
            optimizer.zero_grad()
            out = model(left, right, iters=iters)
            predictions = list(out[1]) + [out[0]] if name == "selective_igev" else list(out)
            predictions = [p if name == "selective_igev" else -p for p in predictions]
            official_sequence_loss(predictions, target).backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            times.append(time.perf_counter() - start)
    else:
        model.eval()
        autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=row == "bf16")
        untimed = 0 if row == "full" else 1
        calls = untimed + (1 if row == "full" else repeats)
        with torch.no_grad(), autocast:
            for _ in range(calls):
                start = time.perf_counter()
                model(left, right, iters=iters, test_mode=True)
                times.append(time.perf_counter() - start)
    return {"seconds": statistics.median(times[untimed:]), "peak_gib": peak_rss_gib()}


# ---- the port ----------------------------------------------------------------------------


def run_port(name: str, row: str, height: int, width: int, iters: int, repeats: int, corr: str | None = None) -> dict:
    from selective_jax.inference import prefer_memory_scheduler

    if row == "train":
        from selective_jax.training.host_memory import run_training_on_jemalloc

        run_training_on_jemalloc()  # as train.py does: this process again on jemalloc where installed
    prefer_memory_scheduler()  # as the command-line tools do, before JAX starts its backend
    import jax
    import numpy as np

    from selective_jax.inference import Forward
    from selective_jax.models import get_model_spec

    spec = get_model_spec(name)
    overrides = {"dtype": "bfloat16"} if row == "bf16" else {}
    if row == "full" and name == "selective_igev":
        overrides["max_disp"] = FULL_MAX_DISP
    if corr:
        overrides["corr_implementation"] = corr
    config = spec.config(**overrides)
    variables = spec.init(config)
    left, right = random_pair(height, width)
    start = time.perf_counter()
    if row == "train":
        from selective_jax.training import trainer as trainer_lib

        schedule = trainer_lib.onecycle_schedule(2e-4, 1000)
        trainer = trainer_lib.Trainer(spec, config, iters, schedule)
        state = trainer.replicate(trainer_lib.create_train_state(trainer.model, variables, trainer_lib.make_optimizer(schedule)))
        batch = trainer.global_batch({"left": left, "right": right, "disp": np.full(left.shape[:3], 8.0, np.float32),
                                      "valid": np.ones(left.shape[:3], np.float32)})
        step = trainer.compile_step(state, batch)  # as train.py compiles it
        compile_s = time.perf_counter() - start
        times = []
        for _ in range(TRAIN_WARMUP_STEPS + repeats):
            start = time.perf_counter()
            state, metrics = step(state, batch)
            jax.block_until_ready(metrics)
            times.append(time.perf_counter() - start)
        timed = times[TRAIN_WARMUP_STEPS:]
    elif row == "compile":
        Forward(spec, config, COMPILE_BASE_ITERS).compile(variables, left.shape, left.dtype)  # warms JAX's tracing
        seconds = {COMPILE_BASE_ITERS: [], iters: []}
        for _ in range(repeats):
            for count in seconds:
                forward = Forward(spec, config, count)
                forward.compile(variables, left.shape, left.dtype)
                seconds[count].append(forward.compile_seconds[f"{height}x{width}"])
        return {"seconds": statistics.median(seconds[iters]), "base_seconds": statistics.median(seconds[COMPILE_BASE_ITERS]),
                "peak_gib": peak_rss_gib()}
    else:
        forward = Forward(spec, config, iters)
        forward.compile(variables, left.shape, left.dtype)
        compile_s = time.perf_counter() - start
        timed = [forward(variables, left, right).seconds for _ in range(1 if row == "full" else repeats + 1)]
        timed = timed if row == "full" else timed[1:]
    return {"seconds": statistics.median(timed), "peak_gib": peak_rss_gib(), "compile_s": compile_s}


# ---- the table -------------------------------------------------------------------------


def row_shape(row: str, args) -> tuple[int, int, int]:
    if row == "train":
        return (*args.train_size, TRAIN_ITERS)
    if row == "full":
        return (*args.full_size, FULL_ITERS)
    return (*args.size, args.iters)


def measure(side: str, name: str, row: str, args, corr: str | None = None) -> dict:
    command = [sys.executable, __file__, "--child", side, name, row, "--official", str(args.official),
               "--size", *map(str, args.size), "--iters", str(args.iters), "--repeats", str(args.repeats),
               "--train-size", *map(str, args.train_size), "--full-size", *map(str, args.full_size),
               *(["--corr", corr] if corr else [])]
    try:
        result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=args.timeout)
    except subprocess.TimeoutExpired:
        return {"timeout": args.timeout, "peak_gib": float("nan")}
    lines = result.stdout.strip().splitlines()
    if result.returncode or not lines:
        reason = (result.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": reason[:120], "peak_gib": float("nan")}
    return json.loads(lines[-1])


def measurement_cell(figures: dict) -> str:
    if "error" in figures:
        return f"{'failed':>10} {'':>6}"
    if "timeout" in figures:  # a measurement cut off: its time is at least the limit
        return f"{'>' + format(figures['timeout'], '.0f'):>10} {'':>6}"
    return f"{figures['seconds']:10.2f} {figures['peak_gib']:6.2f}"


def combined(rounds: list[dict]) -> dict:
    """One side's measurements of a row over the rounds: the first failure or cut-off if
    any, else the median time (and compile time) and the largest peak."""
    for figures in rounds:
        if "seconds" not in figures:
            return figures
    figures = {"seconds": statistics.median(f["seconds"] for f in rounds), "peak_gib": max(f["peak_gib"] for f in rounds)}
    if "compile_s" in rounds[0]:
        figures["compile_s"] = statistics.median(f["compile_s"] for f in rounds)
    return figures


def round_ratios(official: list[dict], port: list[dict]) -> list[float]:
    """Each round's port time over the official time, for the rounds both sides completed."""
    return [p["seconds"] / o["seconds"] for o, p in zip(official, port) if "seconds" in o and "seconds" in p]


def time_ratio(official: dict, port: dict, ratios: list[float]) -> str:
    """The median of the rounds' time ratios (:func:`round_ratios`) of a row whose sides
    :func:`combined` gives; against a cut-off official side, a bound."""
    if "seconds" not in port or "error" in official:
        return ""
    if "timeout" in official:
        return f"<{port['seconds'] / official['timeout']:.2f}x"
    return f"{statistics.median(ratios):.2f}x"


def memory_ratio(official: dict, port: dict) -> str:
    if "seconds" not in port or "seconds" not in official:
        return ""
    return f"{port['peak_gib'] / official['peak_gib']:.2f}x"


def cpu_ticks() -> tuple[int, int] | None:
    """(steal, total) CPU ticks since boot from /proc/stat; None where it is not there."""
    try:
        with open("/proc/stat") as stat:
            ticks = [int(value) for value in stat.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    return (ticks[7], sum(ticks)) if len(ticks) == 8 else None


def steal_percent(before: tuple[int, int] | None, after: tuple[int, int] | None) -> str:
    if before is None or after is None or after[1] == before[1]:
        return ""
    return f"{100 * (after[0] - before[0]) / (after[1] - before[1]):.1f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--official", type=Path, required=True, help="a checkout of Windsrain/Selective-Stereo")
    parser.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS))
    parser.add_argument("--models", nargs="+", choices=tuple(OFFICIAL_FOLDER), default=list(OFFICIAL_FOLDER))
    parser.add_argument("--size", type=int, nargs=2, default=(384, 512), metavar=("H", "W"))
    parser.add_argument("--iters", type=int, default=32)
    parser.add_argument("--train-size", type=int, nargs=2, default=(320, 736), metavar=("H", "W"))
    parser.add_argument("--full-size", type=int, nargs=2, default=(1984, 2880), metavar=("H", "W"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=1,
                        help="times each row alternates the official and the port processes; the ratio is the rounds' median")
    parser.add_argument("--timeout", type=float, default=1800.0,
                        help="seconds one measurement may take; a slower one is reported as a lower bound")
    parser.add_argument("--child", nargs=3, metavar=("SIDE", "MODEL", "ROW"), help=argparse.SUPPRESS)
    parser.add_argument("--corr", help=argparse.SUPPRESS)  # the port's corr_implementation in a child
    args = parser.parse_args(argv)
    if args.child:
        side, name, row = args.child
        height, width, iters = row_shape(row, args)
        if side == "official":
            figures = run_official(name, row, args.official, height, width, iters, args.repeats)
        else:
            figures = run_port(name, row, height, width, iters, args.repeats, args.corr)
        print(json.dumps(figures))
        return 0
    if args.rounds < 1:
        parser.error("--rounds takes a count of 1 or more")
    for name in args.models:
        if not (args.official / OFFICIAL_FOLDER[name] / "core").is_dir():
            parser.error(f"{args.official} has no {OFFICIAL_FOLDER[name]}/core: pass a checkout of Windsrain/Selective-Stereo")
    import jax

    print(f"load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores, jax {jax.__version__} "
          f"({jax.devices()[0].platform}); times in s (median), peak resident memory in GiB")
    print(f"{'row':<8} {'model':<15} {'size, iters':<14} {'official s':>10} {'GiB':>6} {'port s':>8} {'GiB':>6} "
          f"{'time ratio':>10} {'memory ratio':>12} {'port compile s':>14} {'steal %':>7}")
    for row in args.rows:
        for name in args.models:
            height, width, iters = row_shape(row, args)
            variants = [(row, None)] + ([("full-alt", "alt")] if row == "full" and name == "selective_raft" else [])
            before = cpu_ticks()
            rounds = {"official": [], **{label: [] for label, _ in variants}}
            for _ in range(args.rounds):
                if row == "compile":  # one process, both counts: the first columns are COMPILE_BASE_ITERS
                    figures = measure("port", name, row, args)
                    rounds["official"].append({**figures, "seconds": figures["base_seconds"]} if "seconds" in figures else figures)
                    rounds[row].append(figures)
                    continue
                rounds["official"].append(measure("official", name, row, args))
                for label, corr in variants:
                    rounds[label].append(measure("port", name, row, args, corr))
            steal = steal_percent(before, cpu_ticks())
            official = combined(rounds["official"])
            for label, _ in variants:
                port = combined(rounds[label])
                each_round = round_ratios(rounds["official"], rounds[label])
                cells = [measurement_cell(figures) for figures in (official, port)]
                ratios = f"{time_ratio(official, port, each_round):>11} {memory_ratio(official, port):>12}"
                print(f"{label:<8} {name:<15} {f'{height}x{width}, {iters}':<14} {cells[0]} {cells[1]} "
                      f"{ratios} {port.get('compile_s', float('nan')):14.1f} {steal:>7}", flush=True)
                if row == "compile":
                    print(f"    compile time in s: the first columns the port at {COMPILE_BASE_ITERS} iterations "
                          "in the same process, not the official code")
                if args.rounds > 1:
                    print(f"    time ratio per round: {' '.join(f'{ratio:.2f}' for ratio in each_round)}")
                for side, figures in (("official", official), ("port", port)):
                    if "error" in figures:
                        print(f"    {side}: {figures['error']}")
                    if "timeout" in figures:
                        print(f"    {side}: stopped after {figures['timeout']:.0f} s (--timeout)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
