"""ONNX export of every registered model: conversion time, file size and agreement with JAX.

    python benchmarks/export_check.py --size 96 128 --iters 4
    python benchmarks/export_check.py --models selective_raft raft_stereo --timing 384 512 32

For each model of ``--models`` (default: every registered one) it writes the random
demo checkpoint (``predict.make_demo_checkpoint``: the fixture's seeded parameters, or
the seeded initialisation of a model without a fixture), runs the export command
(``python -m selective_jax.export ... --format onnx``, batch 1) at ``--size`` with
``--iters`` iterations and times it, then runs the file through onnxruntime (CPU
provider, :class:`~selective_jax.export.OnnxPredictor`) and the JAX test-mode forward of
the same checkpoint (:class:`~selective_jax.inference.Forward`, the default lowerings, not
the export's) on one random pair. It prints one row per model: the conversion's seconds,
the file's MiB, the max abs difference between the two disparities, the max |disparity|
and ok: the difference within ``parity.FORWARD_TOL * max(1, max|disp|)``, the tolerance
tests/test_export.py holds the ONNX files to. A model that fails to convert or to run
gets its row with the error's first line, and the others go on.

``--timing H W ITERS`` also converts the listed models at that size and count and
prints onnxruntime's and JAX's forward time per pair (median of 3, after a warm-up run),
in the same process, batch 1.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import jax
import numpy as np

from selective_jax import export, parity
from selective_jax.inference import Forward, load_model
from selective_jax.models.registry import MODELS
from selective_jax.predict import make_demo_checkpoint

REPEATS = 3


def random_pair(height: int, width: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(1, H, W, 3) float32 images in [0, 255]: smooth random texture, the right view the
    left shifted 4 px left plus noise (a pair with a disparity to find)."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, (height // 8 + 1, width // 8 + 2, 3))
    left = np.repeat(np.repeat(coarse, 8, axis=0), 8, axis=1)[:height, : width + 8]
    left = left + rng.normal(0, 8, left.shape)
    right = np.roll(left, -4, axis=1) + rng.normal(0, 4, left.shape)
    crop = (slice(None, height), slice(None, width))
    return tuple(np.clip(image[crop], 0, 255).astype(np.float32)[None] for image in (left, right))


def convert(checkpoint: Path, output: Path, size: tuple[int, int], iters: int) -> float:
    """Seconds of the export command; raises RuntimeError with its error line if it fails."""
    argv = ["--checkpoint", str(checkpoint), "--size", str(size[0]), str(size[1]), "--iters", str(iters),
            "--format", "onnx", "--output", str(output)]
    errors = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(errors):
        code = export.main(argv)
    seconds = time.perf_counter() - start
    if code != 0:
        lines = errors.getvalue().strip().splitlines() or [f"exit code {code}"]
        raise RuntimeError(lines[-1].removeprefix("error: "))
    return seconds


def demo_onnx(name: str, folder: Path, size: tuple[int, int], iters: int, row: dict) -> tuple[Path, Path]:
    """The model's demo checkpoint and its ONNX file at ``size``; the conversion's seconds go
    into ``row``."""
    checkpoint = make_demo_checkpoint(folder / f"{name}.msgpack", name)
    onnx_file = folder / f"{name}.{size[0]}x{size[1]}.{iters}.onnx"
    row["convert_s"] = convert(checkpoint, onnx_file, size, iters)
    return checkpoint, onnx_file


def error_line(error: Exception) -> str:
    return f"{type(error).__name__}: {(str(error).strip().splitlines() or [''])[0]}"


def check_model(name: str, folder: Path, size: tuple[int, int], iters: int) -> dict:
    """The row of one model: conversion, file size, ONNX-vs-JAX difference (or the error)."""
    row: dict = {"model": name}
    try:
        checkpoint, onnx_file = demo_onnx(name, folder, size, iters, row)
        row["mib"] = onnx_file.stat().st_size / 2**20
        left, right = random_pair(*size)
        onnx_disp, _ = export.OnnxPredictor(onnx_file).run_padded(left, right)
        loaded = load_model(checkpoint, name)
        jax_disp = Forward(loaded.spec, loaded.config, iters)(loaded.variables, left, right).disparity[0]
        row["diff"] = float(np.max(np.abs(onnx_disp - jax_disp)))
        row["max_disp"] = float(np.max(np.abs(jax_disp)))
        row["ok"] = bool(row["diff"] <= parity.FORWARD_TOL * max(1.0, row["max_disp"]))
    except Exception as error:  # one model's failure must not stop the others
        row["ok"] = False
        row["error"] = error_line(error)
    return row


def time_model(name: str, folder: Path, size: tuple[int, int], iters: int) -> dict:
    """onnxruntime's and JAX's median forward seconds per pair after a warm-up."""
    row: dict = {"model": name}
    try:
        checkpoint, onnx_file = demo_onnx(name, folder, size, iters, row)
        left, right = random_pair(*size)
        runner = export.OnnxPredictor(onnx_file)
        runner.run_padded(left, right)
        seconds = []
        for _ in range(REPEATS):
            start = time.perf_counter()
            runner.run_padded(left, right)
            seconds.append(time.perf_counter() - start)
        row["onnx_s"] = statistics.median(seconds)
        del runner
        loaded = load_model(checkpoint, name)
        forward = Forward(loaded.spec, loaded.config, iters)
        forward(loaded.variables, left, right)  # compiles and runs once
        row["jax_s"] = statistics.median(forward(loaded.variables, left, right).seconds for _ in range(REPEATS))
    except Exception as error:
        row["error"] = error_line(error)
    return row


def _size(values: list[int], flag: str) -> tuple[int, int]:
    height, width = values
    if height <= 0 or width <= 0 or height % 32 or width % 32:
        raise SystemExit(f"{flag} {height} {width}: give positive multiples of 32")
    return height, width


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", choices=sorted(MODELS), default=sorted(MODELS),
                        help="default: every registered model")
    parser.add_argument("--size", nargs=2, type=int, default=[96, 128], metavar=("H", "W"),
                        help="the exported size, multiples of 32 (default 96 128)")
    parser.add_argument("--iters", type=int, default=4, help="refinement iterations (default 4)")
    parser.add_argument("--timing", nargs=3, type=int, metavar=("H", "W", "ITERS"),
                        help="also time onnxruntime against JAX at this size and iteration count")
    parser.add_argument("--keep", metavar="DIR", help="write the checkpoints and ONNX files here (default: a temporary folder)")
    args = parser.parse_args(argv)
    size = _size(args.size, "--size")
    timing = None if args.timing is None else (_size(args.timing[:2], "--timing"), args.timing[2])

    import onnxruntime

    device = jax.devices()[0]
    print(f"ONNX export check: {size[0]}x{size[1]}, {args.iters} iterations, batch 1, float32, opset "
          f"{export.ONNX_OPSET}; jax {jax.__version__} on {device.platform}, jax2onnx {metadata.version('jax2onnx')}, "
          f"onnxruntime {onnxruntime.__version__} (CPU provider); random demo weights; "
          f"ok: diff <= {parity.FORWARD_TOL:g} * max(1, max|disp|)", flush=True)
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(args.keep or temporary)
        folder.mkdir(parents=True, exist_ok=True)
        header = f"{'model':<24} {'conversion s':>12} {'file MiB':>9} {'max abs diff':>13} {'max |disp|':>10}  ok"
        print(header + "\n" + "-" * len(header), flush=True)
        rows = []
        for name in args.models:
            row = check_model(name, folder, size, args.iters)
            rows.append(row)
            print(_check_line(row), flush=True)
        failed = [row["model"] for row in rows if not row["ok"]]
        print(f"{len(rows) - len(failed)}/{len(rows)} ok" + (f"; not ok: {', '.join(failed)}" if failed else ""))
        if timing is not None:
            (height, width), iters = timing
            print(f"\nforward time per pair, {height}x{width}, {iters} iterations, batch 1 "
                  f"(median of {REPEATS} after a warm-up)")
            header = f"{'model':<24} {'conversion s':>12} {'onnxruntime s':>14} {'JAX s':>8} {'ratio':>6}"
            print(header + "\n" + "-" * len(header), flush=True)
            for name in args.models:
                print(_timing_line(time_model(name, folder, (height, width), iters)), flush=True)
    return 1 if failed else 0


def _check_line(row: dict) -> str:
    if "diff" not in row:
        converted = f"{row['convert_s']:12.1f} {row['mib']:9.1f}" if "mib" in row else f"{'-':>12} {'-':>9}"
        return f"{row['model']:<24} {converted} {'-':>13} {'-':>10}  no: {row['error']}"
    return (f"{row['model']:<24} {row['convert_s']:12.1f} {row['mib']:9.1f} {row['diff']:13.2e} "
            f"{row['max_disp']:10.3f}  {'yes' if row['ok'] else 'NO'}")


def _timing_line(row: dict) -> str:
    if "error" in row:
        return f"{row['model']:<24} {row.get('convert_s', float('nan')):12.1f}  {row['error']}"
    return (f"{row['model']:<24} {row['convert_s']:12.1f} {row['onnx_s']:14.3f} {row['jax_s']:8.3f} "
            f"{row['onnx_s'] / row['jax_s']:6.2f}")


if __name__ == "__main__":
    sys.exit(main())
