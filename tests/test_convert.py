"""The official-checkpoint converter and the project's checkpoint files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from selective_jax import convert, parity
from selective_jax.convert import CheckpointError, convert_state_dict, load_checkpoint
from selective_jax.models.registry import get_model_spec

FIXTURE = Path(__file__).parent / "fixtures" / "selective_raft.json"
SELECTIVE_RAFT = get_model_spec("selective_raft")


@pytest.fixture(scope="module")
def official_state():
    fixture = parity.Fixture.load(FIXTURE)
    return parity.fixture_state_dict(fixture.manifest, fixture.meta["seed"])


@pytest.fixture(scope="module")
def converted(official_state):
    return convert_state_dict(official_state, SELECTIVE_RAFT, SELECTIVE_RAFT.config())


def test_kernels_are_transposed_once_and_stats_land_in_batch_stats(official_state, converted):
    kernel = converted["params"]["fnet"]["conv1"]["kernel"]
    assert kernel.shape == (7, 7, 3, 64)
    np.testing.assert_array_equal(kernel[2, 5, 1, 17], official_state["fnet.conv1.weight"][17, 1, 2, 5])
    np.testing.assert_array_equal(
        converted["batch_stats"]["cnet"]["layer2_0"]["norm3"]["var"],
        official_state["cnet.layer2.0.downsample.1.running_var"],
    )
    np.testing.assert_array_equal(
        converted["params"]["cnet"]["layer1_0"]["norm1"]["scale"],
        official_state["cnet.layer1.0.norm1.weight"],
    )
    np.testing.assert_array_equal(
        converted["params"]["refinement"]["update_block"]["mask_2"]["bias"],
        official_state["update_block.mask.2.bias"],
    )


def test_data_parallel_prefix_is_stripped(official_state, converted):
    wrapped = {f"module.{k}": v for k, v in official_state.items()}
    again = convert_state_dict(wrapped, SELECTIVE_RAFT, SELECTIVE_RAFT.config())
    np.testing.assert_array_equal(
        again["params"]["sam"]["samconv"]["kernel"], converted["params"]["sam"]["samconv"]["kernel"]
    )


def test_missing_unexpected_and_misshaped_keys_are_named(official_state):
    broken = dict(official_state)
    del broken["cnet.layer4.1.conv2.bias"]
    broken["update_block.extra_head.weight"] = np.zeros((3, 3, 1, 1), np.float32)
    broken["fnet.conv2.weight"] = np.zeros((128, 128, 1, 1), np.float32)
    with pytest.raises(CheckpointError) as error:
        convert_state_dict(broken, SELECTIVE_RAFT, SELECTIVE_RAFT.config())
    message = str(error.value)
    assert "1 missing: params/cnet/layer4_1/conv2/bias" in message
    assert "1 unexpected: update_block.extra_head.weight" in message
    assert "1 mis-shaped: fnet.conv2.weight (128, 128, 1, 1) (expected (256, 128, 1, 1))" in message


def test_aliases_with_different_values_are_refused(official_state):
    broken = dict(official_state)
    broken["cnet.layer3.0.downsample.1.weight"] = broken["cnet.layer3.0.norm3.weight"] + 1
    with pytest.raises(CheckpointError, match="aliases with different values: cnet.layer3.0"):
        convert_state_dict(broken, SELECTIVE_RAFT, SELECTIVE_RAFT.config())


def test_checkpoint_for_another_architecture_is_refused(official_state):
    with pytest.raises(CheckpointError, match="mis-shaped"):
        convert_state_dict(official_state, SELECTIVE_RAFT, SELECTIVE_RAFT.config(corr_levels=2))


def test_pth_converts_on_the_command_line_and_loads_without_torch(tmp_path, official_state, converted):
    pth = tmp_path / "official.pth"
    torch.save({k: torch.from_numpy(np.asarray(v)) for k, v in official_state.items()}, pth)
    out = tmp_path / "converted.msgpack"
    assert convert.main([str(pth), str(out), "--model", "selective_raft"]) == 0
    spec, config, variables = load_checkpoint(out)
    assert spec.name == "selective_raft" and config == SELECTIVE_RAFT.config()
    np.testing.assert_array_equal(
        variables["params"]["refinement"]["update_block"]["gru04"]["large_gru"]["convq"]["kernel"],
        converted["params"]["refinement"]["update_block"]["gru04"]["large_gru"]["convq"]["kernel"],
    )
    # The .pth loads directly too, through the same converter.
    _, _, direct = load_checkpoint(pth, model="selective_raft")
    np.testing.assert_array_equal(direct["params"]["fnet"]["conv2"]["bias"], variables["params"]["fnet"]["conv2"]["bias"])


def test_bad_checkpoint_files_get_clear_errors(tmp_path, converted, capsys):
    missing = tmp_path / "nope.msgpack"
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(missing)
    garbage = tmp_path / "garbage.msgpack"
    garbage.write_bytes(b"\x00\x01not a checkpoint")
    with pytest.raises(CheckpointError, match="not a selective-jax checkpoint"):
        load_checkpoint(garbage)
    good = tmp_path / "good.msgpack"
    convert.save_checkpoint(good, SELECTIVE_RAFT, SELECTIVE_RAFT.config(), converted)
    truncated = tmp_path / "truncated.msgpack"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="not a selective-jax checkpoint"):
        load_checkpoint(truncated)
    with pytest.raises(CheckpointError, match="holds a selective_raft checkpoint, not selective_igev"):
        load_checkpoint(good, model="selective_igev")
    corrupt = _touch(tmp_path / "corrupt.pth")
    assert convert.main([str(corrupt), str(tmp_path / "o.msgpack")]) == 2
    assert "could not read" in capsys.readouterr().err


def _touch(path: Path) -> Path:
    path.write_bytes(b"junk")
    return path
