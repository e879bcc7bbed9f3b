"""The grain pipeline: batches, determinism, resumption (also through orbax), sharding, workers."""

import os

import cv2
import grain
import numpy as np
import orbax.checkpoint as ocp
import pytest

from selective_jax.data import DatasetError, frame_io
from selective_jax.data.pipeline import make_train_iterator
from selective_jax.data.readers import build_dataset
from selective_jax.data.synthetic import SyntheticStereo

SOURCE = SyntheticStereo(12, 72, 120, seed=3, max_disp=16.0)
CROP = (48, 96)


class IndexedSource:
    """Sample i is a 4x4 image filled with i (to read back which records a batch holds)."""

    def __init__(self, size, sparse=False):
        self.size = size
        self.sparse = sparse

    def __len__(self):
        return self.size

    def __getitem__(self, index):
        image = np.full((4, 4, 3), index, np.uint8)
        return {"name": str(index), "left": image, "right": image, "disp": np.full((4, 4), index, np.float32),
                "valid": np.ones((4, 4), np.float32), "sparse": self.sparse}


def _iterator(source=SOURCE, **kw):
    args = dict(batch_size=2, crop_size=CROP, augment="dense", seed=7, worker_count=0, shard_index=0, shard_count=1)
    args.update(kw)
    return make_train_iterator(source, **args)


def _equal(a, b):
    return all(np.array_equal(a[k], b[k]) for k in ("left", "right", "disp", "valid"))


def test_batches_have_the_training_layout():
    batch = next(_iterator())
    assert set(batch) == {"left", "right", "disp", "valid"}
    assert batch["left"].shape == batch["right"].shape == (2,) + CROP + (3,)
    assert batch["disp"].shape == batch["valid"].shape == (2,) + CROP
    assert batch["left"].dtype == np.uint8 and batch["disp"].dtype == batch["valid"].dtype == np.float32
    assert np.isfinite(batch["disp"]).all() and batch["valid"].mean() > 0.5


def test_deterministic_and_seeded():
    a, b, c = _iterator(), _iterator(), _iterator(seed=8)
    first = [next(a) for _ in range(3)]
    assert all(_equal(x, next(b)) for x in first)
    assert not all(_equal(x, next(c)) for x in first)


def test_resume_from_state_gives_the_same_batches():
    run = _iterator()
    for _ in range(3):
        next(run)
    state = run.get_state()
    expected = [next(run) for _ in range(3)]  # crosses the epoch boundary (6 batches/epoch)
    resumed = _iterator()
    resumed.set_state(state)
    assert all(_equal(x, next(resumed)) for x in expected)


def test_orbax_checkpoint_saves_and_restores_the_iterator(tmp_path):
    run = _iterator()
    for _ in range(2):
        next(run)
    manager = ocp.CheckpointManager(os.fspath(tmp_path))
    manager.save(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(run)))
    manager.wait_until_finished()
    expected = next(run)
    resumed = _iterator()
    manager.restore(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(resumed)))
    assert _equal(expected, next(resumed))
    manager.close()


def _indices(iterator):
    return [int(i) for batch in iterator for i in batch["left"][:, 0, 0, 0]]


def test_epochs_are_shuffled_permutations():
    seen = _indices(_iterator(IndexedSource(10), batch_size=1, crop_size=None, augment=None, num_epochs=2))
    assert sorted(seen[:10]) == sorted(seen[10:]) == list(range(10))
    assert seen[:10] != list(range(10)) and seen[:10] != seen[10:]


def test_shards_split_the_records():
    shards = [_indices(_iterator(IndexedSource(10), batch_size=1, crop_size=None, augment=None, num_epochs=1,
                                 shard_index=i, shard_count=2)) for i in range(2)]
    assert len(shards[0]) == len(shards[1]) == 5
    assert sorted(shards[0] + shards[1]) == list(range(10))


def test_worker_processes_give_the_same_batches():
    in_process, workers = _iterator(worker_count=0), _iterator(worker_count=2)
    for _ in range(4):
        assert _equal(next(in_process), next(workers))


def test_shards_side_by_side_are_the_unsharded_batches():
    """Two processes with 2 rows each read the 4-row batches of one process, each only its half
    (GlobalBatchSampler): a multi-host run trains on the data of a one-host run."""
    whole = _iterator(IndexedSource(24), batch_size=4, crop_size=None, augment=None)
    shards = [_iterator(IndexedSource(24), batch_size=2, crop_size=None, augment=None, shard_index=i, shard_count=2)
              for i in range(2)]
    for _ in range(8):  # two epochs
        halves = [next(shard)["left"][:, 0, 0, 0] for shard in shards]
        np.testing.assert_array_equal(np.concatenate(halves), next(whole)["left"][:, 0, 0, 0])


def test_auto_uses_each_samples_augmentor():
    for sparse in (False, True):
        source = SyntheticStereo(4, 72, 120, seed=1)
        flagged = [dict(source[i], sparse=sparse) for i in range(4)]

        class Flagged:
            def __len__(self):
                return 4

            def __getitem__(self, i):
                return flagged[i]  # noqa: B023 (used within the iteration that defines it)

        auto = next(_iterator(Flagged(), augment="auto"))
        explicit = next(_iterator(Flagged(), augment="sparse" if sparse else "dense"))
        other = next(_iterator(Flagged(), augment="dense" if sparse else "sparse"))
        assert _equal(auto, explicit) and not _equal(auto, other)


def test_inf_ground_truth_never_reaches_a_batch_as_nan(tmp_path):
    rng = np.random.default_rng(0)
    for scene in ("a", "b"):
        for view in ("im0", "im1"):
            os.makedirs(f"{tmp_path}/two_view_training/{scene}", exist_ok=True)
            cv2.imwrite(f"{tmp_path}/two_view_training/{scene}/{view}.png", rng.integers(0, 256, (60, 100, 3), dtype=np.uint8))
        os.makedirs(f"{tmp_path}/two_view_training_gt/{scene}")
        disp = rng.uniform(1, 30, (60, 100)).astype(np.float32)
        disp[rng.random((60, 100)) < 0.3] = np.inf
        disp[0, :10] = np.nan
        frame_io.write_pfm(f"{tmp_path}/two_view_training_gt/{scene}/disp0GT.pfm", disp)
        cv2.imwrite(f"{tmp_path}/two_view_training_gt/{scene}/mask0nocc.png", np.full((60, 100), 255, np.uint8))
    source = build_dataset("eth3d", str(tmp_path))
    for augment in ("sparse", "dense", None):
        batch = next(_iterator(source, augment=augment, crop_size=(40, 64)))
        assert np.isfinite(batch["disp"]).all()
        assert 0 < batch["valid"].mean() < 0.85
        assert np.all(batch["disp"][batch["valid"] == 0] == 0)


def test_bad_arguments():
    with pytest.raises(DatasetError, match="augment must be one of"):
        _iterator(augment="heavy")
    with pytest.raises(DatasetError, match="augment='dense' needs a crop_size"):
        _iterator(crop_size=None)
    with pytest.raises(DatasetError, match=r"shard_index 2 must lie in \[0, shard_count=2\)"):
        _iterator(shard_index=2, shard_count=2)
