"""Export a model's test-mode forward for deployment: serialized StableHLO (``jax.export``).

    python -m selective_jax.export --checkpoint sceneflow.msgpack --size 384 512 --iters 32 \
        --format stablehlo --output selective_igev.stablehlo
    python -m selective_jax.export --run selective_igev.stablehlo --left im0.png --right im1.png --output disp.npy

The exported function takes two float32 image batches (B, H, W, 3) with values in
[0, 255] and returns the final disparity (B, H, W), float32, positive: the test-mode
forward of ``--iters`` iterations with the weights embedded. Padding is the caller's:
sizes must be multiples of the model's padding multiple (32; ``inference.pad_to_multiple``
pads by edge replication, as the official evaluation). The batch size is symbolic, and so
are height and width (as multiples of 32) where the model traces with symbolic sizes;
otherwise the artifact is fixed to ``--size`` (the command says which). ``--run`` loads
an artifact and runs it with nothing of the model code: it pads the pair, runs, crops.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import export as jax_export

from selective_jax import files
from selective_jax.errors import UserError
from selective_jax.inference import PAD_MULTIPLE, load_model, pad_to_multiple, padding_multiple, unpad
from selective_jax.predict import read_image

FORMATS = ("stablehlo",)


class ExportError(UserError):
    """An export that cannot be made or an artifact that cannot run, with what to do."""


@dataclasses.dataclass(frozen=True)
class Artifact:
    """A serialized forward and what it accepts."""

    data: bytes
    symbolic_size: bool  # height and width symbolic, multiples of ``multiple``
    multiple: int


def embedded_forward(spec, config, variables, iters: int):
    """(left, right) -> disparity, the weights closed over (so they are embedded)."""
    model = spec.build(config)
    return jax.jit(lambda left, right: model.apply(variables, left, right, iters=iters, test_mode=True).astype(jnp.float32))


def export_stablehlo(spec, config, variables, size: tuple[int, int], iters: int) -> Artifact:
    """Serialized StableHLO of the test-mode forward, batch symbolic, and height and width
    symbolic (multiples of the padding multiple) where the model traces that way."""
    multiple = padding_multiple(spec, config)
    height, width = size
    if height % multiple or width % multiple or height <= 0 or width <= 0:
        raise ExportError(f"--size {height} {width} must be positive multiples of {multiple} (the caller pads)")
    forward = embedded_forward(spec, config, variables, iters)
    attempts = ((f"b, {multiple}*h, {multiple}*w, 3", True), (f"b, {height}, {width}, 3", False))
    failures = []
    for shape, symbolic in attempts:
        image = jax.ShapeDtypeStruct(jax_export.symbolic_shape(shape), jnp.float32)
        try:
            exported = jax_export.export(forward)(image, image)
        except Exception as error:  # shape polymorphism errors come as several types
            failures.append(f"{shape}: {type(error).__name__}: {str(error).splitlines()[0]}")
            continue
        return Artifact(exported.serialize(), symbolic, multiple)
    raise ExportError(f"{spec.name} does not export: " + "; ".join(failures))


def load_artifact(path: str | Path) -> jax_export.Exported:
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"--run {path}: no such file; give an artifact written by python -m selective_jax.export")
    try:
        return jax_export.deserialize(bytearray(path.read_bytes()))
    except Exception as error:
        raise ExportError(f"--run {path}: not a serialized StableHLO artifact ({type(error).__name__}); "
                          "export one with python -m selective_jax.export --format stablehlo") from None


def accepted_multiple(exported: jax_export.Exported) -> tuple[int | None, tuple[int, int] | None]:
    """(multiple, None) for symbolic height and width, (None, (H, W)) for a fixed size."""
    _, height, width, _ = exported.in_avals[0].shape
    if isinstance(height, int) and isinstance(width, int):
        return None, (height, width)
    match = re.fullmatch(r"(\d+)\*\w+", str(height))
    return (int(match.group(1)) if match else 1), None


def run_artifact(exported: jax_export.Exported, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Disparity (H, W) of one uint8 RGB pair: padded by edge replication to what the
    artifact accepts, run, cropped back."""
    multiple, fixed = accepted_multiple(exported)
    padded_left, padding = pad_to_multiple(left, multiple or PAD_MULTIPLE)
    padded_right, _ = pad_to_multiple(right, multiple or PAD_MULTIPLE)
    if fixed is not None and padded_left.shape[:2] != fixed:
        raise ExportError(
            f"this artifact takes {fixed[0]}x{fixed[1]} images (after padding to 32); the pair is "
            f"{left.shape[0]}x{left.shape[1]}: export it again with --size for this size"
        )
    batch = [jnp.asarray(image[None], jnp.float32) for image in (padded_left, padded_right)]
    return unpad(np.asarray(exported.call(*batch))[0], padding)


def _export_command(args: argparse.Namespace) -> int:
    if args.checkpoint is None or args.size is None or args.output is None:
        raise ExportError("exporting needs --checkpoint, --size H W and --output (or --run FILE to run an artifact)")
    if args.iters < 1:
        raise ExportError(f"--iters must be at least 1, got {args.iters}")
    output = Path(args.output)
    _check_output(output)
    loaded = load_model(args.checkpoint, args.model, overrides={"dtype": args.precision})
    artifact = export_stablehlo(loaded.spec, loaded.config, loaded.variables, tuple(args.size), args.iters)
    _write(output, lambda: files.write_bytes(output, artifact.data))
    sizes = (f"any height and width that are multiples of {artifact.multiple}" if artifact.symbolic_size
             else f"{args.size[0]}x{args.size[1]} only (the model does not trace with symbolic sizes)")
    print(f"wrote {output} ({len(artifact.data) / 2**20:.1f} MiB): {loaded.spec.name}, {args.iters} iterations, "
          f"{args.precision}, StableHLO; any batch size, {sizes}")
    return 0


def _run_command(args: argparse.Namespace) -> int:
    if not (args.left and args.right):
        raise ExportError("--run needs --left and --right image files")
    if args.output:
        _check_output(Path(args.output))
    exported = load_artifact(args.run)
    left, right = read_image(args.left), read_image(args.right)
    if left.shape != right.shape:
        raise ExportError(f"--left is {left.shape[1]}x{left.shape[0]} and --right {right.shape[1]}x{right.shape[0]}: "
                          "a rectified pair has one size")
    disparity = run_artifact(exported, left, right)
    if args.output:
        _write(Path(args.output), lambda: files.write_npy(args.output, disparity.astype(np.float32)))
    print(f"disparity {disparity.shape[1]}x{disparity.shape[0]}: min {disparity.min():.2f}, "
          f"max {disparity.max():.2f} px" + (f" -> {args.output}" if args.output else ""))
    return 0


def _check_output(path: Path) -> None:
    problem = files.output_problem(path, "--output")
    if problem:
        raise ExportError(problem)


def _write(path: Path, write) -> None:
    try:
        write()
    except OSError as error:
        raise ExportError(f"--output {files.write_problem(path, error)}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m selective_jax.export", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", help="a converted .msgpack, an official .pth or a training workdir")
    parser.add_argument("--model", help="the registered model (read from a .msgpack, told from a .pth's keys)")
    parser.add_argument("--size", nargs=2, type=int, metavar=("H", "W"), help="image size to trace (multiples of 32)")
    parser.add_argument("--iters", type=int, default=32, help="refinement iterations (default 32)")
    parser.add_argument("--precision", choices=("float32", "bfloat16"), default="float32")
    parser.add_argument("--format", choices=FORMATS, default="stablehlo")
    parser.add_argument("--output", help="the artifact (export) or a .npy of the disparity (--run)")
    parser.add_argument("--run", metavar="FILE", help="run an exported artifact on --left/--right instead of exporting")
    parser.add_argument("--left", help="left image (with --run)")
    parser.add_argument("--right", help="right image (with --run)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run_command(args) if args.run else _export_command(args)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
