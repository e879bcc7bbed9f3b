"""Issue 17: no silent wrong numbers, no lost outputs, one clear line for every bad input.

Each case runs the real command (in this process, through its ``main``) or the real
function on real files, and asserts the exit status and the message. The commands that
refuse before any model runs compile nothing; those that predict share two tiny
checkpoints and one compiled shape (the suite's compilation cache serves repeats).
"""

from __future__ import annotations

import hashlib
import json
import resource
import shutil
import signal
import struct
import sys
import zlib
from pathlib import Path

import cv2
import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
import torch
from absl import app, flags
from flax import serialization

import train
from configs import smoke
from selective_jax import convert, evaluation, metrics, parity, predict
from selective_jax.convert import load_checkpoint, save_checkpoint
from selective_jax.data import frame_io
from selective_jax.errors import CheckpointError, ConfigError
from selective_jax.inference import Forward
from selective_jax.models.registry import get_model_spec
from selective_jax.training import trainer

REPO = Path(__file__).resolve().parent.parent
SMOKE = str(REPO / "configs" / "smoke.py")
RAFT = get_model_spec("selective_raft")
TINY_ARCH = {"hidden_dim": 32, "n_gru_layers": 2, "corr_levels": 2, "corr_radius": 2, "encoder_dims": [32, 48, 64],
             "feature_dim": 64}
TINY_RAFT = RAFT.config(**TINY_ARCH)
NAN_ITERS = 3  # a disparity update of 3e38 px overflows to inf, then the look-up makes NaN
H, W = 32, 64


# ----------------------------------------------------------------------------- helpers


def zeros(spec, config) -> dict:
    return jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), spec.variable_shapes(config))


def one_line_error(capsys, code: int) -> str:
    """The command's exit status must be 2 and its stderr one ``error:`` line; returns it."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def write_rgb(path: Path, seed: int = 0) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)
    assert cv2.imwrite(str(path), rgb)
    return str(path)


def png_declaring(width: int, height: int) -> bytes:
    """A PNG whose header declares ``width`` x ``height`` pixels (and holds almost none)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 8)) + chunk(b"IEND", b"")


def sceneflow_tree(root: Path, gt: float = 5.0) -> Path:
    for side in ("left", "right"):
        write_rgb(root / f"frames_finalpass/TEST/A/0000/{side}/0000.png")
    path = root / "disparity/TEST/A/0000/left/0000.pfm"
    path.parent.mkdir(parents=True, exist_ok=True)
    frame_io.write_pfm(str(path), np.full((H, W), gt, np.float32))
    return root


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def zero_checkpoint(tmp_path_factory) -> Path:
    """A tiny Selective-RAFT with every weight 0 (it predicts disparity 0)."""
    path = tmp_path_factory.mktemp("checkpoints") / "zero.msgpack"
    save_checkpoint(path, RAFT, TINY_RAFT, zeros(RAFT, TINY_RAFT))
    return path


@pytest.fixture(scope="module")
def nan_checkpoint(tmp_path_factory) -> Path:
    """Finite weights (loaded without complaint) whose prediction is NaN: the disparity
    head's bias adds 3e38 px per iteration."""
    variables = zeros(RAFT, TINY_RAFT)
    variables["params"]["refinement"]["update_block"]["disp_head"]["conv2"]["bias"] = np.full((1,), 3e38, np.float32)
    path = tmp_path_factory.mktemp("checkpoints") / "nan_output.msgpack"
    save_checkpoint(path, RAFT, TINY_RAFT, variables)
    return path


@pytest.fixture(scope="module")
def official_state() -> dict:
    fixture = parity.Fixture.load(REPO / "tests" / "fixtures" / "selective_raft.json")
    state = parity.fixture_state_dict(fixture.manifest, fixture.meta["seed"])
    return {key: torch.from_numpy(np.asarray(value)) for key, value in state.items()}


@pytest.fixture(scope="module")
def official_pth(official_state, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("official") / "selective_raft.pth"
    torch.save(official_state, path)
    return path


def tiny_run(**changes):
    """The smoke config at its smallest: one GRU level, 1-iteration steps and validation."""
    config = smoke.get_config()
    config.num_steps, config.checkpoint_every, config.log_every = 2, 1, 1
    config.train_iters = config.valid_iters = config.batch_size = 1
    config.data.num_pairs, config.data.crop_size = 4, (H, W)
    config.validation.num_pairs, config.validation.height, config.validation.width = 1, H, W
    config.arch.n_gru_layers, config.arch.corr_levels, config.arch.corr_radius = 1, 1, 2
    for key, value in changes.items():
        *parents, leaf = key.split(".")
        target = config
        for parent in parents:
            target = target[parent]
        target[leaf] = value
    return config


@pytest.fixture(scope="module")
def trained_workdir(tmp_path_factory) -> Path:
    """A 2-step run with a checkpoint after each step; tests work on copies."""
    workdir = tmp_path_factory.mktemp("runs") / "tiny"
    trainer.train_and_evaluate(tiny_run(), workdir)
    return workdir


def tensorboard_scalars(workdir: Path) -> dict[str, dict[int, float]]:
    """Every scalar of a run's TensorBoard events (TFRecord files: length, its CRC, the
    record, its CRC)."""
    from tensorboardX.proto import event_pb2

    scalars: dict[str, dict[int, float]] = {}
    for path in sorted((workdir / "tensorboard").glob("events.out.tfevents.*")):
        data, offset = path.read_bytes(), 0
        while offset < len(data):
            length = int.from_bytes(data[offset:offset + 8], "little")
            event = event_pb2.Event.FromString(data[offset + 12:offset + 12 + length])
            offset += 12 + length + 4
            for value in event.summary.value:
                scalars.setdefault(value.tag, {})[event.step] = value.simple_value
    return scalars


def test_tensorboard_gets_finite_scalars_and_a_rate_from_the_second_log_step(trained_workdir):
    scalars = tensorboard_scalars(trained_workdir)
    assert set(scalars["train/loss"]) == {1, 2} and set(scalars["validation/epe"]) == {2}, scalars
    assert set(scalars["train/steps_per_second"]) == {2}  # the first interval holds the compile
    assert scalars["train/steps_per_second"][2] > 0
    assert all(np.isfinite(value) for series in scalars.values() for value in series.values()), scalars


def copy_run(workdir: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(workdir, tmp_path / "run"))


def run_train(argv: list[str], monkeypatch) -> int:
    """``python train.py ARGS`` in this process, as its ``__main__`` runs it. config_flags
    reads the overrides from sys.argv and defines a flag per override, which a later
    parse in this process would define again: they are removed after each run."""
    argv = ["train.py", *argv]
    monkeypatch.setattr(sys, "argv", argv)
    try:
        with pytest.raises(SystemExit) as exit_:
            app.run(train.main, argv=argv, flags_parser=train.parse_flags)
    finally:
        for name in [name for name in flags.FLAGS if name.startswith("config.")]:
            delattr(flags.FLAGS, name)
    return exit_.value.code


# ---------------------------------------------- 1. non-finite predictions are errors


def test_metrics_count_a_non_finite_prediction_as_an_error():
    gt = np.full((2, 2), 5.0, np.float32)
    pred = np.array([[5.0, np.nan], [np.inf, 5.5]], np.float32)
    valid = np.ones_like(gt)
    assert metrics.bad1(pred, gt, valid) == 0.5 and metrics.d1(pred, gt, valid) == 0.5
    assert metrics.epe(pred, gt, valid) == np.inf  # reported, not dropped
    assert metrics.non_finite(pred, valid) == 2
    protocol = evaluation.eth3d_protocol()
    stats = evaluation.pair_stats(protocol, "p", pred, gt, {"all": valid > 0})
    assert stats.non_finite == 2
    assert evaluation.aggregate(protocol, [stats]) == {"bad1": 50.0, "epe": np.inf}


def test_predict_eval_and_validation_report_non_finite_pixels(nan_checkpoint, tmp_path, capsys):
    left, right = write_rgb(tmp_path / "l.png"), write_rgb(tmp_path / "r.png")
    gt = tmp_path / "gt.pfm"
    frame_io.write_pfm(str(gt), np.full((H, W), 5.0, np.float32))
    assert predict.main(["--checkpoint", str(nan_checkpoint), "--left", left, "--right", right, "--gt", str(gt),
                         "--iters", str(NAN_ITERS), "--outputs", "npy", "--output-dir", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert (f"l: EPE inf px, D1 (>3 px) 100.00%, bad-1 100.00%, bad-2 100.00%; {H * W} valid pixels predicted "
            "NaN or inf, each counted as an error") in out

    output = tmp_path / "eval.json"
    assert evaluation.main(["--checkpoint", str(nan_checkpoint), "--dataset", "sceneflow", "--root",
                            str(sceneflow_tree(tmp_path / "sf")), "--iters", str(NAN_ITERS), "--output", str(output),
                            "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "| selective_raft |      inf |   100.00 |   100.00 |" in out
    assert f"{H * W} counted pixels predicted NaN or inf: each counts as an error of inf px" in out
    assert json.loads(output.read_text())["non_finite_pixels"] == {str(NAN_ITERS): H * W}

    _, config, variables = load_checkpoint(nan_checkpoint)
    sample = {"left": np.zeros((H, W, 3), np.uint8), "right": np.zeros((H, W, 3), np.uint8),
              "disp": np.full((H, W), 5.0, np.float32), "valid": np.ones((H, W), np.float32)}
    result = trainer.validate(Forward(RAFT, config, NAN_ITERS), variables, [sample])
    assert result == {"epe": np.inf, "d1": 1.0, "non_finite": H * W}


# ------------------------------------------------ 2. NaN, inf and non-float weights


def test_convert_refuses_non_finite_and_integer_tensors_by_name(official_state, tmp_path, capsys):
    broken = dict(official_state)
    broken["fnet.conv1.weight"] = broken["fnet.conv1.weight"].clone()
    broken["fnet.conv1.weight"][0, 0, 0, 0] = float("inf")
    broken["cnet.conv1.bias"] = broken["cnet.conv1.bias"].to(torch.int32)
    pth = tmp_path / "broken.pth"
    torch.save(broken, pth)
    line = one_line_error(capsys, convert.main([str(pth), str(tmp_path / "out.msgpack"), "--model", "selective_raft"]))
    assert "1 not floating point: cnet.conv1.bias (int32)" in line
    assert "1 holding NaN or inf: fnet.conv1.weight" in line and "use another checkpoint" in line
    assert not (tmp_path / "out.msgpack").exists()


def test_reduced_precision_needs_the_flag(official_state, tmp_path, capsys):
    pth = tmp_path / "half.pth"
    torch.save({k: v.half() if v.is_floating_point() else v for k, v in official_state.items()}, pth)
    out = tmp_path / "out.msgpack"
    line = one_line_error(capsys, convert.main([str(pth), str(out), "--model", "selective_raft"]))
    assert "tensors in reduced precision: cam.fc.0.weight (float16)" in line and "--allow-reduced-precision" in line
    assert convert.main([str(pth), str(out), "--model", "selective_raft", "--allow-reduced-precision"]) == 0
    _, _, variables = load_checkpoint(out)
    assert variables["params"]["fnet"]["conv1"]["kernel"].dtype == np.float32


@pytest.mark.parametrize("value, problem", [(np.nan, "1 holding NaN or inf: params/fnet/conv1/bias"),
                                            (np.int32(0), "1 not floating point: params/fnet/conv1/bias (int32)")],
                         ids=["nan", "int32"])
def test_converted_checkpoints_with_bad_weights_are_refused(value, problem, tmp_path, capsys):
    variables = zeros(RAFT, TINY_RAFT)
    bias = variables["params"]["fnet"]["conv1"]["bias"]
    variables["params"]["fnet"]["conv1"]["bias"] = np.full(bias.shape, value)
    path = tmp_path / "bad.msgpack"
    save_checkpoint(path, RAFT, TINY_RAFT, variables)
    line = one_line_error(capsys, predict.main(["--checkpoint", str(path), "--example", "motorcycle"]))
    assert str(path) in line and problem in line


def test_a_workdir_with_non_finite_weights_is_refused(tmp_path, capsys):
    variables = zeros(RAFT, TINY_RAFT)
    variables["params"]["fnet"]["conv1"]["kernel"] = np.full_like(variables["params"]["fnet"]["conv1"]["kernel"], np.nan)
    with ocp.CheckpointManager((tmp_path / "run" / "checkpoints").absolute()) as manager:
        manager.save(3, args=ocp.args.Composite(state=ocp.args.StandardSave(variables)))
        manager.wait_until_finished()
    config = tmp_path / "tiny.py"
    config.write_text("import ml_collections\n\n\ndef get_config():\n    return ml_collections.ConfigDict("
                      f"{{'model': 'selective_raft', 'arch': {TINY_ARCH!r}}})\n")
    line = one_line_error(capsys, evaluation.main([
        "--checkpoint", str(tmp_path / "run"), "--config", str(config), "--dataset", "sceneflow",
        "--root", str(sceneflow_tree(tmp_path / "sf")), "--output", str(tmp_path / "e.json")]))
    assert f"checkpoint step 3 in {tmp_path / 'run'}" in line and "holding NaN or inf: params/fnet/conv1/kernel" in line


# ---------------------------------- 3. a corrupt newest checkpoint falls back, kept


def _truncate_a_file(step_dir: Path) -> Path:
    data = max((p for p in (step_dir / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data.write_bytes(data.read_bytes()[:10])
    return data


def test_resume_falls_back_to_the_newest_step_that_restores(trained_workdir, tmp_path, capsys):
    workdir = copy_run(trained_workdir, tmp_path)
    truncated = _truncate_a_file(workdir / "checkpoints" / "2")
    summary = trainer.train_and_evaluate(tiny_run(), workdir)
    err = capsys.readouterr().err
    assert f"warning: checkpoint step 2 in {workdir} does not restore (" in err
    assert f"moved it to {workdir / 'corrupt_checkpoints' / '2'} and resumed from step 1" in err
    assert "Traceback" not in err
    kept = workdir / "corrupt_checkpoints" / "2" / truncated.relative_to(workdir / "checkpoints" / "2")
    assert kept.stat().st_size == 10  # kept as it was
    assert summary["steps"] == 2 and sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["1", "2"]
    before = json.loads((trained_workdir / "summary.json").read_text())
    assert summary["epe_after"] == pytest.approx(before["epe_after"])  # step 2 trained again, alike


def test_resume_without_a_checkpoint_that_restores_moves_nothing(trained_workdir, tmp_path):
    workdir = copy_run(trained_workdir, tmp_path)
    for step in ("1", "2"):
        _truncate_a_file(workdir / "checkpoints" / step)
    with pytest.raises(CheckpointError, match=r"no checkpoint in .*checkpoints restores \(step 2: .*; step 1: .*\): "
                                              r"move that folder aside to start the run over"):
        trainer.train_and_evaluate(tiny_run(), workdir)
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["1", "2"]
    assert not (workdir / "corrupt_checkpoints").exists()


# ------------------------------------------------------ 4. no output lost or overwritten


def test_two_left_images_with_one_name_are_refused(zero_checkpoint, tmp_path, capsys):
    images = [write_rgb(tmp_path / name) for name in ("a.png", "a.jpg", "b.png", "b.jpg")]
    line = one_line_error(capsys, predict.main(["--checkpoint", str(zero_checkpoint), "--left", *images[:2],
                                                "--right", *images[2:], "--output-dir", str(tmp_path / "out")]))
    assert f"--left {images[1]} and {images[0]} would both write outputs named 'a'" in line
    assert not (tmp_path / "out").exists()


def test_existing_outputs_need_overwrite(zero_checkpoint, tmp_path, capsys):
    left, right = write_rgb(tmp_path / "l.png"), write_rgb(tmp_path / "r.png")
    argv = ["--checkpoint", str(zero_checkpoint), "--left", left, "--right", right, "--iters", "1",
            "--outputs", "npy", "pfm", "--output-dir", str(tmp_path / "out")]
    npy = tmp_path / "out" / "npy" / "l.npy"
    assert predict.main(argv) == 0
    npy.write_bytes(b"mine")
    capsys.readouterr()
    line = one_line_error(capsys, predict.main(argv))
    assert "2 output files exist already" in line and "--overwrite" in line
    assert npy.read_bytes() == b"mine"
    assert predict.main([*argv, "--overwrite"]) == 0
    assert "(replaced 2 existing files)" in capsys.readouterr().out
    np.testing.assert_array_equal(np.load(npy), np.zeros((H, W), np.float32))


# ----------------------------------------- 5. the source survives; writes are atomic


def test_convert_onto_its_input_is_refused(official_pth, tmp_path, capsys):
    before = digest(official_pth)
    same = tmp_path / ".." / tmp_path.name / ".." / official_pth.parent.name / official_pth.name
    for output in (official_pth, same):
        line = one_line_error(capsys, convert.main([str(official_pth), str(output), "--model", "selective_raft"]))
        assert f"the output {output} is the input checkpoint" in line and "give another output path" in line
    assert digest(official_pth) == before


def test_a_failed_write_leaves_the_old_checkpoint(zero_checkpoint, tmp_path):
    target = tmp_path / "model.msgpack"
    shutil.copy(zero_checkpoint, target)
    before = digest(target)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (4096, hard))  # writes past 4 KiB fail, as on a full disk
    try:
        with pytest.raises(CheckpointError, match=f"cannot write {target}: File too large"):
            save_checkpoint(target, RAFT, TINY_RAFT, zeros(RAFT, TINY_RAFT))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)
    assert digest(target) == before and [p.name for p in tmp_path.iterdir()] == ["model.msgpack"]


# ------------------------------------------------------- 6. resume keeps to the config


def test_resume_with_another_network_is_refused(trained_workdir, tmp_path):
    workdir = copy_run(trained_workdir, tmp_path)
    with pytest.raises(ConfigError, match=r"trains another network than --config gives \(arch.hidden_dim 32 -> 64\)"):
        trainer.train_and_evaluate(tiny_run(**{"arch.hidden_dim": 64}), workdir)
    with pytest.raises(ConfigError, match=r"\(model 'selective_raft' -> 'raft_stereo'\)"):
        trainer.train_and_evaluate(tiny_run(model="raft_stereo"), workdir)


def test_resume_with_another_recipe_needs_allow_changes_and_keeps_the_history(trained_workdir, tmp_path, capsys):
    workdir = copy_run(trained_workdir, tmp_path)
    stored = (workdir / "config.json").read_text()
    with pytest.raises(ConfigError, match=r"another recipe \(data.crop_size \[32, 64\] -> \[32, 96\], lr 0.001 -> 0.002\)"
                                          r": give its config, pass --config.allow_changes=True"):
        trainer.train_and_evaluate(tiny_run(lr=2e-3, **{"data.crop_size": (32, 96)}), workdir)
    assert (workdir / "config.json").read_text() == stored
    # Run settings change freely; with allow_changes the recipe change is recorded.
    trainer.train_and_evaluate(tiny_run(lr=2e-3, log_every=5, allow_changes=True), workdir)
    assert f"resuming {workdir} at step 2 with recipe changes (lr 0.001 -> 0.002)" in capsys.readouterr().out
    (entry,) = json.loads((workdir / "config_history.json").read_text())
    assert entry["from_step"] == 2 and entry["changes"] == {"lr": {"before": 0.001, "after": 0.002}}
    assert entry["previous_config"] == json.loads(stored)
    assert json.loads((workdir / "config.json").read_text())["lr"] == 2e-3


# -------------------------------------- 7. outputs checked before the work, not after


def test_eval_checks_its_output_first_and_prints_the_table_before_writing(zero_checkpoint, tmp_path, capsys):
    common = ["--checkpoint", str(zero_checkpoint), "--dataset", "sceneflow", "--root",
              str(sceneflow_tree(tmp_path / "sf")), "--iters", "1", "--no-progress"]
    (tmp_path / "folder.json").mkdir()
    line = one_line_error(capsys, evaluation.main([*common, "--output", str(tmp_path / "folder.json")]))
    assert line == f"error: --output {tmp_path / 'folder.json'} is a folder: give a file name"
    assert evaluation.main([*common, "--output", "/dev/full"]) == 2  # a real full disk, after the evaluation
    captured = capsys.readouterr()
    assert "| selective_raft |    5.000 |   100.00 |   100.00 |" in captured.out
    assert captured.err == ("error: --output cannot write /dev/full: No space left on device; the disk is full: "
                            "free some space or write elsewhere\n")


@pytest.mark.parametrize("below", ["", "sub"])
def test_predict_output_dir_on_a_file(below, zero_checkpoint, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    output_dir = tmp_path / "file" / below
    line = one_line_error(capsys, predict.main(["--checkpoint", str(zero_checkpoint), "--example", "motorcycle",
                                                "--output-dir", str(output_dir)]))
    where = " is a file" if not below else f": {tmp_path / 'file'} is a file, not a folder"
    assert line == f"error: --output-dir {output_dir.as_posix().rstrip('/')}{where}; give a folder (it is created if missing)"


# ------------------------------------------------------ 8. one line for every bad input


@pytest.mark.parametrize("content, message", [
    (b"", "empty file (0 bytes)"),
    (png_declaring(100_000, 100_000), "its header declares more pixels than OpenCV decodes"),
], ids=["zero bytes", "over the pixel limit"])
def test_unreadable_images_in_predict_and_the_dataset_readers(content, message, zero_checkpoint, tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(content)
    line = one_line_error(capsys, predict.main(["--checkpoint", str(zero_checkpoint), "--left", str(bad), "--right",
                                                write_rgb(tmp_path / "r.png"), "--output-dir", str(tmp_path / "out")]))
    assert line.startswith(f"error: {bad}: {message}")
    root = sceneflow_tree(tmp_path / "sf")
    shutil.copy(bad, root / "frames_finalpass/TEST/A/0000/left/0000.png")
    line = one_line_error(capsys, evaluation.main(["--checkpoint", str(zero_checkpoint), "--dataset", "sceneflow",
                                                   "--root", str(root), "--no-progress", "--output",
                                                   str(tmp_path / "e.json")]))
    assert line.startswith(f"error: {root / 'frames_finalpass/TEST/A/0000/left/0000.png'}: {message}")


def _with_stored_config(source: Path, target: Path, edit) -> Path:
    payload = serialization.msgpack_restore(source.read_bytes())
    payload["config"] = edit(json.loads(payload["config"]))
    target.write_bytes(serialization.msgpack_serialize(payload))
    return target


@pytest.mark.parametrize("edit, message", [
    (lambda c: json.dumps({k: v for k, v in c.items() if k != "hidden_dim"}),
     "its stored config lacks hidden_dim (taken at the default); missing none; unexpected none; mis-shaped params/cam"),
    (lambda c: json.dumps({**c, "hiden_dim": 32}), "its stored config has keys selective_raft does not know: hiden_dim"),
    (lambda c: "{not json", "its stored config is not valid JSON (Expecting property name"),
    (lambda c: json.dumps({**c, "hidden_dim": "32"}), "its stored config's hidden_dim must be an integer, got '32'"),
], ids=["missing key", "unknown key", "bad JSON", "wrong type"])
def test_checkpoint_config_problems_name_the_file_and_the_key(edit, message, zero_checkpoint, tmp_path, capsys):
    path = _with_stored_config(zero_checkpoint, tmp_path / "edited.msgpack", edit)
    line = one_line_error(capsys, predict.main(["--checkpoint", str(path), "--example", "motorcycle"]))
    assert line.startswith(f"error: --checkpoint {path}") and message in line and "--model" not in line


@pytest.mark.parametrize("output, message", [
    ("missing/out.msgpack", "the folder {tmp}/missing does not exist: create it or choose another path"),
    ("/dev/full", "cannot write /dev/full: No space left on device; the disk is full: free some space"),
], ids=["missing folder", "full disk"])
def test_convert_to_a_missing_folder_or_a_full_disk(output, message, official_pth, tmp_path, capsys):
    output = output if output.startswith("/") else str(tmp_path / output)
    line = one_line_error(capsys, convert.main([str(official_pth), output, "--model", "selective_raft"]))
    assert message.format(tmp=tmp_path) in line


@pytest.mark.parametrize("arch, message", [
    ("[2]", "--arch must be a JSON object of official options"),
    ("{n_gru_layers: 2}", "--arch is not valid JSON"),
    ('{"n_gru_layers": "2"}', "--arch n_gru_layers must be an integer, got '2'"),
    ('{"hiden_dim": 64}', "--arch has no official option 'hiden_dim' (did you mean 'hidden_dim'?)"),
], ids=["not an object", "not JSON", "wrong type", "unknown key"])
def test_bad_arch(arch, message, official_pth, tmp_path, capsys):
    line = one_line_error(capsys, convert.main([str(official_pth), str(tmp_path / "o.msgpack"), "--model",
                                                "selective_raft", "--arch", arch]))
    assert message in line


@pytest.mark.parametrize("flags_, message", [
    (["--config.arch.hiden_dim=32"], "the config has no key 'hiden_dim' (Did you mean \"hidden_dim\""),
    (["--config.num_steps=many"], "flag --config.num_steps=many: invalid literal for int()"),
    (["--config.data.crop_size=32,64,96"], "--config.data.crop_size must be two positive integers"),
    (["--config.num_steps=0"], "--config.num_steps must be a positive integer, got 0"),
    (["--workdir={file}"], "--workdir {file} is a file: give a folder"),
], ids=["unknown key", "bad value", "bad crop", "zero steps", "workdir is a file"])
def test_train_config_errors(flags_, message, tmp_path, capsys, monkeypatch):
    file = tmp_path / "file"
    file.write_text("x")
    argv = [f"--config={SMOKE}", f"--workdir={tmp_path / 'run'}", *(f.format(file=file) for f in flags_)]
    line = one_line_error(capsys, run_train(argv, monkeypatch))
    assert message.format(file=file) in line
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_eval_of_a_workdir_with_another_network(trained_workdir, tmp_path, capsys):
    workdir = copy_run(trained_workdir, tmp_path)
    argv = ["--checkpoint", str(workdir), "--config", SMOKE, "--dataset", "sceneflow",
            "--root", str(sceneflow_tree(tmp_path / "sf")), "--no-progress", "--output", str(tmp_path / "e.json")]
    line = one_line_error(capsys, evaluation.main(argv))
    assert f"--checkpoint {workdir} trains another network than --config gives (arch.corr_levels 1 -> 2" in line
    (workdir / "config.json").unlink()  # a workdir that does not say: the shapes do
    line = one_line_error(capsys, evaluation.main(argv))
    assert f"checkpoint step 2 in {workdir} does not fit the config's network (missing or mis-shaped: " in line


def test_max_disp_is_bounded_by_the_image_width(tmp_path, capsys):
    spec = get_model_spec("selective_igev")
    config = spec.config(hidden_dims=(16, 16, 16), n_gru_layers=1, corr_radius=2, max_disp=32)
    checkpoint = tmp_path / "igev.msgpack"
    save_checkpoint(checkpoint, spec, config, zeros(spec, config))
    line = one_line_error(capsys, predict.main([
        "--checkpoint", str(checkpoint), "--left", write_rgb(tmp_path / "l.png"), "--right", write_rgb(tmp_path / "r.png"),
        "--max-disp", "65536", "--output-dir", str(tmp_path / "out")]))
    assert line == (f"error: --max-disp 65536 exceeds the width of the images ({W} px, padded): a disparity cannot be "
                    f"larger than the image; give at most {W}")


@pytest.mark.parametrize("bounds", [("0", "inf"), ("nan", "10")])
def test_colour_range_must_be_finite(bounds, zero_checkpoint, capsys):
    line = one_line_error(capsys, predict.main(["--checkpoint", str(zero_checkpoint), "--example", "motorcycle",
                                                "--color-range", *bounds]))
    assert "--color-range MIN MAX must be finite numbers of px" in line
