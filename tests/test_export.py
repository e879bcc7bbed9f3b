"""Export: the serialized StableHLO forward of a converted official checkpoint gives the
official final disparity, for any batch size, run from the artifact alone; so does its
ONNX file run by onnxruntime, through the prediction command."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from selective_jax import export, parity, predict
from selective_jax.data import frame_io
from selective_jax.models.registry import get_model_spec
from tests.test_eval import write_rgb
from tests.test_predict import BF16_MEAN_ERROR_OF_MAX, BF16_OFF_BY_3PX_FRACTION

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def igev_artifact(tmp_path_factory):
    """Selective-IGEV with the fixture's parameters, exported at the fixture's size and
    iteration count (the converter's path, as for an official checkpoint)."""
    folder = tmp_path_factory.mktemp("export")
    checkpoint = predict.make_demo_checkpoint(folder / "selective_igev.msgpack", "selective_igev")
    fixture = parity.Fixture.load(FIXTURES / "selective_igev.json")
    height, width = fixture.meta["size"]
    artifact = folder / "selective_igev.stablehlo"
    assert export.main(["--checkpoint", str(checkpoint), "--size", str(height), str(width),
                        "--iters", str(fixture.meta["iters"]), "--output", str(artifact)]) == 0
    return artifact, fixture, checkpoint


def test_exported_forward_gives_the_official_disparity(igev_artifact, tmp_path):
    artifact, fixture, _ = igev_artifact
    for side in ("image1", "image2"):
        write_rgb(tmp_path / f"{side}.png", fixture.arrays[side])
    out = tmp_path / "disp.npy"
    assert export.main(["--run", str(artifact), "--left", str(tmp_path / "image1.png"),
                        "--right", str(tmp_path / "image2.png"), "--output", str(out)]) == 0
    official = fixture.arrays["disp_up"][-1]  # the IGEV family predicts positive disparity
    error = np.max(np.abs(np.load(out) - official))
    assert error <= parity.FORWARD_TOL * max(1.0, np.max(np.abs(official))), error


def test_the_artifact_takes_any_batch_and_a_larger_size(igev_artifact):
    artifact, fixture, _ = igev_artifact
    exported = export.load_artifact(artifact)
    assert export.accepted_multiple(exported) == (32, None)  # height and width symbolic
    left, right = (fixture.arrays[k].astype(np.float32) for k in ("image1", "image2"))
    pair = exported.call(np.stack([left, left[:, ::-1].copy()]), np.stack([right, right[:, ::-1].copy()]))
    assert pair.shape == (2, *left.shape[:2])
    official = fixture.arrays["disp_up"][-1]
    assert np.max(np.abs(pair[0] - official)) <= parity.FORWARD_TOL * max(1.0, np.max(np.abs(official)))
    assert not np.allclose(pair[0], pair[1])  # the second pair is a different scene
    wider = exported.call(np.pad(left, ((0, 0), (0, 32), (0, 0)), mode="edge")[None],
                          np.pad(right, ((0, 0), (0, 32), (0, 0)), mode="edge")[None])
    assert wider.shape == (1, left.shape[0], left.shape[1] + 32)


def test_bfloat16_artifact_stays_within_the_prediction_bound(tmp_path):
    """Selective-RAFT's fixture checkpoint exported in bfloat16 against the official float32
    disparity, within the prediction command's bfloat16 bounds (tests/test_predict.py)."""
    checkpoint = predict.make_demo_checkpoint(tmp_path / "selective_raft.msgpack", "selective_raft")
    fixture = parity.Fixture.load(FIXTURES / "selective_raft.json")
    height, width = fixture.meta["size"]
    artifact = tmp_path / "selective_raft_bf16.stablehlo"
    assert export.main(["--checkpoint", str(checkpoint), "--size", str(height), str(width), "--iters",
                        str(fixture.meta["iters"]), "--precision", "bfloat16", "--output", str(artifact)]) == 0
    left, right = (fixture.arrays[k].astype(np.float32)[None] for k in ("image1", "image2"))
    disparity = np.asarray(export.load_artifact(artifact).call(left, right))[0]
    official = -fixture.arrays["disp_up"][-1]
    error = np.abs(disparity - official)
    assert np.all(np.isfinite(disparity))
    assert error.mean() <= BF16_MEAN_ERROR_OF_MAX * np.max(np.abs(official))
    assert np.mean(error > 3.0) <= BF16_OFF_BY_3PX_FRACTION
    assert error.mean() > parity.FORWARD_TOL * max(1.0, np.max(np.abs(official)))  # bfloat16 ran


def test_bad_export_requests_get_one_line(igev_artifact, tmp_path, capsys):
    artifact, _, checkpoint = igev_artifact
    cases = [
        (["--checkpoint", str(checkpoint), "--size", "100", "128", "--output", str(tmp_path / "a")],
         "--size 100 128 must be positive multiples of 32"),
        (["--checkpoint", str(checkpoint), "--size", "96", "128", "--output", str(tmp_path / "missing/a")],
         "does not exist: create it or choose another path"),
        (["--run", str(checkpoint), "--left", "x.png", "--right", "y.png"], "not a serialized StableHLO artifact"),
        (["--run", str(tmp_path / "none.stablehlo"), "--left", "x.png", "--right", "y.png"], "no such file"),
    ]
    for argv, message in cases:
        assert export.main(argv) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


# ------------------------------------------------------------------------------ ONNX
# ONNX export needs the onnx extra and jax2onnx (README, Install); CI installs both.


def _export_onnx(folder: Path, model: str, *extra: str) -> tuple[Path, parity.Fixture, Path]:
    checkpoint = predict.make_demo_checkpoint(folder / f"{model}.msgpack", model)
    fixture = parity.Fixture.load(FIXTURES / f"{model}.json")
    height, width = fixture.meta["size"]
    onnx_file = folder / f"{model}.onnx"
    assert export.main(["--checkpoint", str(checkpoint), "--size", str(height), str(width), "--iters",
                        str(fixture.meta["iters"]), "--format", "onnx", "--output", str(onnx_file), *extra]) == 0
    return onnx_file, fixture, checkpoint


@pytest.fixture(scope="module")
def raft_onnx(tmp_path_factory):
    """Selective-RAFT with the fixture's parameters as an ONNX file (batch 1)."""
    return _export_onnx(tmp_path_factory.mktemp("onnx"), "selective_raft")


@pytest.fixture(scope="module")
def igev_onnx(tmp_path_factory):
    return _export_onnx(tmp_path_factory.mktemp("onnx"), "selective_igev")


def _official(fixture: parity.Fixture) -> np.ndarray:
    """The fixture's final disparity, positive (the RAFT family's official output is negative)."""
    sign = -1.0 if fixture.meta["model"] in ("selective_raft", "raft_stereo", "dlnr") else 1.0
    return sign * fixture.arrays["disp_up"][-1]


def _within_parity(disparity: np.ndarray, official: np.ndarray) -> float:
    error = float(np.max(np.abs(disparity - official)))
    assert error <= parity.FORWARD_TOL * max(1.0, float(np.max(np.abs(official)))), error
    return error


def test_onnx_file_of_selective_igev_gives_the_official_disparity(igev_onnx):
    onnx_file, fixture, _ = igev_onnx
    runner = export.OnnxPredictor(onnx_file)
    assert (runner.name, runner.iters, runner.precision, runner.batch) == ("selective_igev", fixture.meta["iters"], "float32", 1)
    left, right = (fixture.arrays[k][None] for k in ("image1", "image2"))
    disparity, maps = runner.run_padded(left, right)
    assert maps == () and disparity.shape == (1, *fixture.meta["size"])
    _within_parity(disparity[0], _official(fixture))


def test_predict_runs_an_onnx_file_with_outputs_and_metrics(raft_onnx, tmp_path, capsys):
    """``predict --backend onnxruntime``: the official disparity, its outputs, the metrics
    against a ground truth, and more pairs than the file's batch (run one by one)."""
    onnx_file, fixture, _ = raft_onnx
    official = _official(fixture)
    image1, image2 = fixture.arrays["image1"], fixture.arrays["image2"]
    write_rgb(tmp_path / "left" / "a.png", image1)
    write_rgb(tmp_path / "right" / "a.png", image2)
    write_rgb(tmp_path / "left" / "b.png", image2[:, ::-1].copy())  # the mirrored pair: right becomes left
    write_rgb(tmp_path / "right" / "b.png", image1[:, ::-1].copy())
    (tmp_path / "gt").mkdir()
    for name, gt in (("a", official), ("b", official[:, ::-1])):
        frame_io.write_pfm(str(tmp_path / "gt" / f"{name}.pfm"), np.ascontiguousarray(gt, np.float32))
    out = tmp_path / "out"
    assert predict.main(["--backend", "onnxruntime", "--onnx", str(onnx_file), "--left", str(tmp_path / "left/*.png"),
                         "--right", str(tmp_path / "right/*.png"), "--gt", str(tmp_path / "gt/*.pfm"),
                         "--batch-size", "2", "--outputs", "npy", "color", "--output-dir", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"selective_raft, {fixture.meta['iters']} iterations, float32, onnxruntime: 2 pairs" in printed
    assert "mean of 2 pairs" in printed and "EPE" in printed
    disparity = np.load(out / "npy" / "a.npy")
    _within_parity(disparity, official)
    assert (out / "color" / "a.png").is_file() and (out / "npy" / "b.npy").is_file()
    assert not np.allclose(np.load(out / "npy" / "b.npy"), disparity)  # a different scene, not the batch filler


def test_the_onnx_lowerings_keep_the_parameters_and_the_outputs():
    """The export's lowerings read the same parameter tree as the default ones; the
    lax.scan iterations give the nn.scan's every-iteration outputs (both 3D conv lowerings
    are test_igev's; the end-to-end parity of the export is the ONNX tests')."""
    spec = get_model_spec("selective_raft")
    config = spec.config(hidden_dim=32, encoder_dims=(16, 16, 32), feature_dim=32, n_gru_layers=2, corr_levels=2)
    lowered = export.onnx_config(config)
    assert lowered.iteration_lowering == "lax_scan"
    assert jax.tree_util.tree_map(lambda s: (s.shape, s.dtype), spec.variable_shapes(config)) == \
        jax.tree_util.tree_map(lambda s: (s.shape, s.dtype), spec.variable_shapes(lowered))
    rng = np.random.default_rng(0)
    left = rng.uniform(0, 255, (1, 64, 128, 3)).astype(np.float32)
    right = np.roll(left, -3, axis=2)
    variables = spec.init(config)
    scanned, looped = (_training_outputs(spec.build(c), variables, left, right) for c in (config, lowered))
    assert scanned.shape == (3, 1, 64, 128)
    np.testing.assert_array_equal(np.asarray(looped), np.asarray(scanned))


def _training_outputs(model, variables, left, right):
    return jax.jit(lambda v: model.apply(v, left, right, iters=3)["disp_preds"])(variables)


def test_bad_onnx_requests_get_one_line(raft_onnx, tmp_path, capsys, monkeypatch):
    onnx_file, fixture, checkpoint = raft_onnx
    size = [str(n) for n in fixture.meta["size"]]
    export_cases = [
        (["--precision", "bfloat16"], "onnxruntime's CPU provider has no bfloat16 Conv"),
        (["--batch", "0"], "--batch must be at least 1, got 0: an ONNX file has a fixed batch size"),
    ]
    for extra, message in export_cases:
        argv = ["--checkpoint", str(checkpoint), "--size", *size, "--format", "onnx", "--output", str(tmp_path / "x.onnx")]
        assert export.main(argv + extra) == 2
        assert message in capsys.readouterr().err
    assert export.main(["--checkpoint", str(checkpoint), "--size", *size, "--batch", "2",
                        "--output", str(tmp_path / "x.stablehlo")]) == 2
    assert "--batch is for --format onnx" in capsys.readouterr().err
    assert export.main(["--run", str(onnx_file), "--left", "a.png", "--right", "b.png"]) == 2
    assert "--backend onnxruntime --onnx FILE" in capsys.readouterr().err
    assert not (tmp_path / "x.onnx").exists()

    image1, image2 = fixture.arrays["image1"], fixture.arrays["image2"]
    for name, image in (("l", image1), ("r", image2), ("wl", np.tile(image1, (1, 2, 1))), ("wr", np.tile(image2, (1, 2, 1)))):
        write_rgb(tmp_path / f"{name}.png", image)
    pair = ["--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"), "--output-dir", str(tmp_path / "out")]
    wider = ["--left", str(tmp_path / "wl.png"), "--right", str(tmp_path / "wr.png"), "--output-dir", str(tmp_path / "out")]
    onnx = ["--backend", "onnxruntime", "--onnx", str(onnx_file)]
    predict_cases = [
        (["--backend", "onnxruntime", *pair], "give --onnx FILE"),
        (["--onnx", str(onnx_file), *pair], "--onnx FILE runs with --backend onnxruntime"),
        ([*onnx, "--checkpoint", str(checkpoint), *pair], "--checkpoint: an ONNX file has its model, weights"),
        ([*onnx, "--iters", "3", *pair], f"runs {fixture.meta['iters']} iterations, fixed at export"),
        ([*onnx, "--outputs", "attention", *pair], "an ONNX file returns the disparity only"),
        (["--backend", "onnxruntime", "--onnx", str(checkpoint), *pair], "onnxruntime cannot load it"),
        ([*onnx, *wider], f"this ONNX file takes {size[0]}x{size[1]} images (after padding to 32)"),
    ]
    for argv, message in predict_cases:
        assert predict.main(argv) == 2, argv
        assert message in capsys.readouterr().err

    monkeypatch.setitem(sys.modules, "jax2onnx", None)  # as if not installed
    assert export.main(["--checkpoint", str(checkpoint), "--size", *size, "--format", "onnx",
                        "--output", str(tmp_path / "x.onnx")]) == 2
    assert "pip install --no-deps jax2onnx==0.17.1" in capsys.readouterr().err
