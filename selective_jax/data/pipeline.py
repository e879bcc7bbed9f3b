"""The grain training pipeline: seeded shuffling, sharding by JAX process, multiprocess
augmentation workers, batching, and an iterator whose state orbax checkpoints.

The global batches are the same for any number of processes and workers
(:class:`GlobalBatchSampler`): a run on two hosts trains on exactly the data of a run on
one host with two devices.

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

import sys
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


class GlobalBatchSampler:
    """One seeded order of the records for every process: process ``p`` of ``n`` reads
    rows ``[p * b, (p + 1) * b)`` of each global batch of ``n * b`` rows, and only those.

    grain's sharded ``IndexSampler`` shuffles each process's contiguous share of the records
    on its own, so the global batches would change with the process count. Here record
    keys and random draws are those of one unsharded ``IndexSampler`` at the record's global
    position. The position also accounts for the loader's ``worker_count`` workers, which
    each batch the records they read and take turns: the loader's batches come out in the
    global order for any worker count. With ``num_epochs`` the tail that does not fill a
    batch on every worker of every process is dropped.
    """

    def __init__(self, num_records: int, *, batch_size: int, shard_count: int, worker_count: int, seed: int,
                 num_epochs: int | None):
        self._order = grain.samplers.IndexSampler(num_records, shuffle=True, seed=seed, num_epochs=num_epochs)
        self._batch_size = batch_size
        self._shard_count = shard_count
        self._workers = max(worker_count, 1)  # 0: batched in this process, like one worker
        block = batch_size * shard_count * self._workers
        self._length = (len(self._order) if num_epochs else sys.maxsize) // block * block
        self._repr = (f"GlobalBatchSampler(num_records={num_records}, batch_size={batch_size}, "
                      f"shard_count={shard_count}, worker_count={worker_count}, seed={seed}, num_epochs={num_epochs})")

    def __len__(self) -> int:
        return self._length

    def __repr__(self) -> str:
        return self._repr  # grain checks it when it restores an iterator's state

    def __getitem__(self, index: int) -> grain.RecordMetadata:
        if not 0 <= index < self._length:
            raise IndexError(f"{index} is outside [0, {self._length})")
        # The loader asks for index * shard_count + shard of its local index; its worker w
        # reads local indices w, w + workers, ...; batch t of worker w is its batch t * workers + w.
        shard, local = index % self._shard_count, index // self._shard_count
        in_worker, worker = divmod(local, self._workers)
        worker_batch, row = divmod(in_worker, self._batch_size)
        batch = worker_batch * self._workers + worker
        drawn = self._order[(batch * self._shard_count + shard) * self._batch_size + row]
        return grain.RecordMetadata(index=index, record_key=drawn.record_key, rng=drawn.rng)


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
    ``batch_size`` is per process) and augmented in ``worker_count`` processes. Each record
    and its random draws depend only on ``seed`` and its position in one global order
    (:class:`GlobalBatchSampler`), so the batches are the same for any ``worker_count``, and
    the processes' batches side by side are the same for any process count. A saved state
    belongs to its worker and process counts: resume with the same ones. The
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
    sampler = GlobalBatchSampler(len(source), batch_size=batch_size, shard_count=shard_count,
                                 worker_count=worker_count, seed=seed, num_epochs=num_epochs)
    loader = grain.DataLoader(
        data_source=source,
        sampler=sampler,
        shard_options=grain.sharding.ShardOptions(shard_index, shard_count, drop_remainder=True),
        operations=[TrainingSample(augment, config), grain.transforms.Batch(batch_size, drop_remainder=True)],
        worker_count=worker_count,
        worker_buffer_size=worker_buffer_size,
        read_options=read_options or grain.ReadOptions(num_threads=4, prefetch_buffer_size=4 * batch_size),
    )
    return iter(loader)
