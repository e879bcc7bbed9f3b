"""Export: the serialized StableHLO forward of a converted official checkpoint gives the
official final disparity, for any batch size, run from the artifact alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from selective_jax import export, parity, predict
from tests.test_eval import write_rgb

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
