"""The grain training pipeline: seeded shuffling, sharding by JAX process, multiprocess
augmentation workers, batching, and an iterator whose state orbax checkpoints.

Checkpointing with orbax (grain registers its handler for these argument types)::

    manager.save(step, args=ocp.args.Composite(
        train_state=ocp.args.StandardSave(state),
        data=grain.checkpoint.CheckpointSave(iterator)))
    manager.restore(step, args=ocp.args.Composite(
        train_state=ocp.args.StandardRestore(abstract_state),
        data=grain.checkpoint.CheckpointRestore(iterator)))

or, without orbax, ``iterator.get_state()`` (bytes) and ``iterator.set_state(state)``.
"""

from __future__ import annotations

from typing import Any, Sequence

import grain
import numpy as np

from selective_jax.data import augment as augment_lib
from selective_jax.errors import DatasetError

TRAIN_KEYS = ("left", "right", "disp", "valid")
AUGMENT_KINDS = ("dense", "sparse", "auto", None)


class TrainingSample(grain.transforms.RandomMap):
    """Augments one sample (or only crops it) and keeps the training keys.

    ``augment``: ``"dense"``/``"sparse"`` use that official augmentor for every sample;
    ``"auto"`` uses the one each sample's ``sparse`` flag names, as the official mixtures do
    (each dataset brings its own augmentor); ``None`` only crops (if ``crop_size``).
    """

    def __init__(self, augment: str | None, config: augment_lib.AugmentConfig | None):
        self.augment = augment
        self.config = config

    def random_map(self, sample: dict, rng: np.random.Generator) -> dict:
        kind = self.augment
        if kind == "auto":
            kind = "sparse" if sample.get("sparse", False) else "dense"
        if kind == "dense":
            return augment_lib.augment_dense(sample, rng, self.config)
        if kind == "sparse":
            return augment_lib.augment_sparse(sample, rng, self.config)
        if self.config is not None:
            return augment_lib.random_crop(sample, rng, self.config.crop_size)
        return {key: sample[key] for key in TRAIN_KEYS}


def _default_shard(shard_index: int | None, shard_count: int | None) -> tuple[int, int]:
    if shard_index is None or shard_count is None:
        import jax

        shard_index = jax.process_index() if shard_index is None else shard_index
        shard_count = jax.process_count() if shard_count is None else shard_count
    if not 0 <= shard_index < shard_count:
        raise DatasetError(f"shard_index {shard_index} must lie in [0, shard_count={shard_count})")
    return shard_index, shard_count


def make_train_iterator(
    source: Any,
    *,
    batch_size: int,
    crop_size: Sequence[int] | None,
    augment: str | None,
    seed: int,
    worker_count: int = 0,
    shard_index: int | None = None,
    shard_count: int | None = None,
    num_epochs: int | None = None,
    spatial_scale: tuple[float, float] = (-0.2, 0.4),
    saturation_range: tuple[float, float] = (0.0, 1.4),
    gamma: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0),
    yjitter: bool = True,
    worker_buffer_size: int = 2,
    read_options: grain.ReadOptions | None = None,
) -> grain.DataLoaderIterator:
    """An iterator of training batches ``{left, right, disp, valid}`` with a leading batch axis.

    ``source`` is any random-access source (``len``, ``[i]``) of samples. Records are shuffled
    by ``seed`` each epoch (``num_epochs=None`` repeats forever), split across JAX processes
    (``shard_index``/``shard_count`` default to ``jax.process_index()``/``jax.process_count()``;
    ``batch_size`` is per process) and augmented in ``worker_count`` processes. Each record's
    random draws depend only on ``seed`` and its position in the sampling order, so the same
    samples come out for any ``worker_count``; how they are grouped into batches depends on
    it (each grain worker batches the records it reads), so resume with the same count. The
    augmentation options are the official training arguments (``--spatial_scale``,
    ``--saturation_range``, ``--img_gamma``, ``not --noyjitter``). ``read_options`` sets each
    worker's source-reading threads and read-ahead; the default (4 threads, 4 batches ahead)
    bounds memory, where grain's own (16 threads, 500 records: gigabytes of decoded pairs per
    worker) would not.
    """
    if augment not in AUGMENT_KINDS:
        raise DatasetError(f"augment must be one of {AUGMENT_KINDS}, got {augment!r}")
    if augment is not None and crop_size is None:
        raise DatasetError(f"augment={augment!r} needs a crop_size")
    if batch_size < 1:
        raise DatasetError(f"batch_size must be >= 1, got {batch_size}")
    if len(source) == 0:
        raise DatasetError(f"{source!r} is empty")
    shard_index, shard_count = _default_shard(shard_index, shard_count)
    config = None
    if crop_size is not None:
        config = augment_lib.AugmentConfig(
            crop_size=(int(crop_size[0]), int(crop_size[1])), min_scale=spatial_scale[0], max_scale=spatial_scale[1],
            saturation_range=tuple(saturation_range), gamma=tuple(gamma), yjitter=yjitter)
    sampler = grain.samplers.IndexSampler(
        num_records=len(source),
        shard_options=grain.sharding.ShardOptions(shard_index, shard_count, drop_remainder=True),
        shuffle=True,
        num_epochs=num_epochs,
        seed=seed,
    )
    loader = grain.DataLoader(
        data_source=source,
        sampler=sampler,
        operations=[TrainingSample(augment, config), grain.transforms.Batch(batch_size, drop_remainder=True)],
        worker_count=worker_count,
        worker_buffer_size=worker_buffer_size,
        read_options=read_options or grain.ReadOptions(num_threads=4, prefetch_buffer_size=4 * batch_size),
    )
    return iter(loader)
