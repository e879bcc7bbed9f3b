"""Export a model's test-mode forward for deployment: serialized StableHLO (``jax.export``) or ONNX.

    python -m selective_jax.export --checkpoint sceneflow.msgpack --size 384 512 --iters 32 \
        --format stablehlo --output selective_igev.stablehlo
    python -m selective_jax.export --run selective_igev.stablehlo --left im0.png --right im1.png --output disp.npy
    python -m selective_jax.export --checkpoint sceneflow.msgpack --size 384 512 --iters 32 \
        --format onnx --output selective_igev.onnx
    python -m selective_jax.predict --backend onnxruntime --onnx selective_igev.onnx --left im0.png --right im1.png

The exported function takes two float32 image batches (B, H, W, 3) with values in
[0, 255] and returns the final disparity (B, H, W), float32, positive: the test-mode
forward of ``--iters`` iterations with the weights embedded. Padding is the caller's:
sizes must be multiples of the model's padding multiple (32; ``inference.pad_to_multiple``
pads by edge replication, as the official evaluation). The batch size is symbolic, and so
are height and width (as multiples of 32) where the model traces with symbolic sizes;
otherwise the artifact is fixed to ``--size`` (the command says which). ``--run`` loads
an artifact and runs it with nothing of the model code: it pads the pair, runs, crops.

ONNX (the ``onnx`` extra and jax2onnx, see the README): the same forward converted by
jax2onnx to opset :data:`ONNX_OPSET`, for a fixed batch (``--batch``, default 1) and the
fixed ``--size`` (a symbolic batch does not convert: jax2onnx folds the batch of the
two views' concatenation into a 0-size slice). Two lowerings make the model convertible,
export only (same parameters, same sums): the refinement iterations as a ``jax.lax.scan``
instead of Flax's ``nn.scan`` (``iteration_lowering``; jax2onnx patches ``jnp.shape``,
which nn.scan needs concrete) that becomes one ONNX ``Loop``, and the IGEV family's 3D
convolutions as 2D convolutions over the depth taps (``conv3d_lowering``, the CPU default
already; jax2onnx converts no ``lax`` 3D convolution). DLNR's conditional final refinement is an
ONNX ``If``. float32 only: onnxruntime's CPU provider has no bfloat16 ``Conv``. The file
carries the model, iterations and precision in its metadata;
:class:`OnnxPredictor` runs it for ``predict --backend onnxruntime``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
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
from selective_jax.parts.layers import cpu_conv_forms
from selective_jax.predict import read_image

FORMATS = ("stablehlo", "onnx")
ONNX_OPSET = 23
# Config fields that make a model convertible by jax2onnx (module docstring), where the
# model's config has them.
ONNX_LOWERING = {"iteration_lowering": "lax_scan", "conv3d_lowering": "conv2d"}
JAX2ONNX_INSTALL = 'pip install -e ".[onnx]" && pip install --no-deps jax2onnx==0.17.1'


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


def _checked_size(spec, config, size: tuple[int, int]) -> tuple[int, int, int]:
    """(height, width, padding multiple) of an export request, refused unless the sizes
    are positive multiples of the model's padding multiple."""
    multiple = padding_multiple(spec, config)
    height, width = size
    if height % multiple or width % multiple or height <= 0 or width <= 0:
        raise ExportError(f"--size {height} {width} must be positive multiples of {multiple} (the caller pads)")
    return height, width, multiple


def export_stablehlo(spec, config, variables, size: tuple[int, int], iters: int) -> Artifact:
    """Serialized StableHLO of the test-mode forward, batch symbolic, and height and width
    symbolic (multiples of the padding multiple) where the model traces that way."""
    height, width, multiple = _checked_size(spec, config, size)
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


def onnx_config(config):
    """``config`` with the lowerings jax2onnx converts (module docstring)."""
    fields = {f.name for f in dataclasses.fields(config)}
    return dataclasses.replace(config, **{k: v for k, v in ONNX_LOWERING.items() if k in fields})


def export_onnx(spec, config, variables, size: tuple[int, int], iters: int, batch: int = 1) -> bytes:
    """The serialized ONNX model of the test-mode forward for (batch, H, W, 3) images."""
    height, width, multiple = _checked_size(spec, config, size)
    if batch < 1:
        raise ExportError(f"--batch must be at least 1, got {batch}: an ONNX file has a fixed batch size "
                          "(a symbolic batch does not convert); export one file per batch size you run")
    if config.dtype != "float32":
        raise ExportError(f"--precision {config.dtype} with --format onnx: onnxruntime's CPU provider has no "
                          f"{config.dtype} Conv, so the file could not run here; export float32 (or use --format stablehlo)")
    to_onnx = _jax2onnx()
    config = onnx_config(config)
    model = spec.build(config)

    def forward(left, right):
        return model.apply(variables, left, right, iters=iters, test_mode=True).astype(jnp.float32)

    image = jax.ShapeDtypeStruct((batch, height, width, 3), jnp.float32)
    plugin_log = logging.getLogger("jax2onnx.plugins.plugin_system")
    level = plugin_log.level
    plugin_log.setLevel(logging.ERROR)  # it names every optional plugin whose library (equinox...) is absent
    try:
        with cpu_conv_forms(False):  # onnxruntime's Conv has its own algorithms
            proto = to_onnx(forward, [image, image], model_name=spec.name, opset=ONNX_OPSET,
                            input_names=["left", "right"], output_names=["disparity"])
    except Exception as error:  # the converter raises whatever its plugins raise
        raise ExportError(f"{spec.name} does not convert to ONNX with jax2onnx: {type(error).__name__}: "
                          f"{str(error).splitlines()[0] if str(error) else ''}") from None
    finally:
        plugin_log.setLevel(level)
    # jax2onnx's transpose folding leaves stale shapes on intermediate values, which
    # onnxruntime refuses (a Conv's NCHW output annotated NHWC); it infers them itself.
    del proto.graph.value_info[:]
    metadata = {"model": spec.name, "iters": str(iters), "precision": config.dtype, "multiple": str(multiple)}
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = f"selective_jax.{key}", value
    return proto.SerializeToString()


def _jax2onnx():
    try:
        from jax2onnx import to_onnx
    except ImportError:
        raise ExportError(f"--format onnx needs jax2onnx and onnx, which are not installed: {JAX2ONNX_INSTALL}") from None
    return to_onnx


class OnnxPredictor:
    """An exported ONNX file run by onnxruntime (CPU), with the interface
    :func:`selective_jax.predict.predict_pairs` uses: ``run_padded`` takes any number of
    padded pairs of the file's size and runs them in batches of the file's batch size
    (a short one filled up with copies of its last pair)."""

    attention = False
    attention_levels = 0

    def __init__(self, path: str | Path):
        path = Path(path)
        if not path.is_file():
            raise ExportError(f"--onnx {path}: no such file; export one with python -m selective_jax.export --format onnx")
        try:
            import onnxruntime
        except ImportError:
            raise ExportError(f"--backend onnxruntime needs onnxruntime, which is not installed: {JAX2ONNX_INSTALL}") from None
        options = onnxruntime.SessionOptions()
        options.log_severity_level = 3  # not the notes on initializers the converter left unused
        try:
            self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as error:
            raise ExportError(f"--onnx {path}: onnxruntime cannot load it ({type(error).__name__}): give a file "
                              "written by python -m selective_jax.export --format onnx") from None
        metadata = self.session.get_modelmeta().custom_metadata_map
        if "selective_jax.model" not in metadata:
            raise ExportError(f"--onnx {path}: not written by python -m selective_jax.export (no selective_jax "
                              "metadata): export it with --format onnx")
        self.name = metadata["selective_jax.model"]
        self.iters = int(metadata["selective_jax.iters"])
        self.precision = metadata["selective_jax.precision"]
        self.multiple = int(metadata.get("selective_jax.multiple", PAD_MULTIPLE))
        inputs = self.session.get_inputs()
        self.input_names = [i.name for i in inputs]
        self.batch, self.height, self.width = inputs[0].shape[:3]

    def is_compiled(self, shape, dtype) -> bool:
        return True

    def run_padded(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, tuple]:
        """(N, H, W, 3) padded pairs -> the disparity (N, H, W)."""
        if left.shape[1:3] != (self.height, self.width):
            raise ExportError(
                f"this ONNX file takes {self.height}x{self.width} images (after padding to {self.multiple}); a pair "
                f"pads to {left.shape[1]}x{left.shape[2]}: export it again with --size {left.shape[1]} {left.shape[2]}"
            )
        out = []
        for start in range(0, len(left), self.batch):
            chunk = [np.asarray(images[start:start + self.batch], np.float32) for images in (left, right)]
            fill = self.batch - len(chunk[0])
            chunk = [np.concatenate([c, np.repeat(c[-1:], fill, axis=0)]) for c in chunk]
            out.append(self.session.run(None, dict(zip(self.input_names, chunk)))[0][:self.batch - fill])
        return np.concatenate(out), ()


def load_artifact(path: str | Path) -> jax_export.Exported:
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"--run {path}: no such file; give an artifact written by python -m selective_jax.export")
    try:
        return jax_export.deserialize(bytearray(path.read_bytes()))
    except Exception as error:
        onnx_hint = (" (an ONNX file runs with python -m selective_jax.predict --backend onnxruntime --onnx FILE)"
                     if path.suffix == ".onnx" else "")
        raise ExportError(f"--run {path}: not a serialized StableHLO artifact ({type(error).__name__}); "
                          f"export one with python -m selective_jax.export --format stablehlo{onnx_hint}") from None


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
    if args.batch is not None and args.format != "onnx":
        raise ExportError("--batch is for --format onnx: a StableHLO artifact takes any batch size")
    output = Path(args.output)
    _check_output(output)
    if args.format == "onnx":
        _jax2onnx()  # before loading the model: say what to install first
    loaded = load_model(args.checkpoint, args.model, overrides={"dtype": args.precision})
    if args.format == "onnx":
        batch = 1 if args.batch is None else args.batch
        data = export_onnx(loaded.spec, loaded.config, loaded.variables, tuple(args.size), args.iters, batch)
        _write(output, lambda: files.write_bytes(output, data))
        print(f"wrote {output} ({len(data) / 2**20:.1f} MiB): {loaded.spec.name}, {args.iters} iterations, "
              f"{args.precision}, ONNX opset {ONNX_OPSET}; batch {batch} and {args.size[0]}x{args.size[1]} only "
              "(an ONNX file has a fixed size); run it with python -m selective_jax.predict --backend onnxruntime "
              f"--onnx {output}")
        return 0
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
    parser.add_argument("--format", choices=FORMATS, default="stablehlo",
                        help="stablehlo (any batch, symbolic sizes) or onnx (needs jax2onnx; fixed batch and size)")
    parser.add_argument("--batch", type=int, help="--format onnx: the file's fixed batch size (default 1; "
                        "a symbolic batch does not convert)")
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
