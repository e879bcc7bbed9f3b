"""tensorflow-datasets builders: each dataset's download folder -> array_record, and back.

``prepare`` runs the folder reader of ``readers.build_dataset`` and writes every pair as
PNG bytes (images, lossless) and float32 tensors (disparity, valid, nocc) in array_record
files, with no TensorFlow needed; ``data_source`` reads them back with ``tfds.data_source``
as a random-access source of the same sample dicts, so the grain pipeline of ``pipeline``
streams it unchanged (``data_dir`` may be a bucket path for TPU pods).

Command line::

    python -m selective_jax.data.tfds_builders --dataset kitti2015 --root /data/kitti/2015 \\
        --data_dir /data/tfds [--splits train test]
"""

from __future__ import annotations

import argparse
import os
from typing import Any

import numpy as np

from selective_jax.data import frame_io
from selective_jax.data.readers import DATASET_NAMES, build_dataset
from selective_jax.errors import DatasetError

try:
    import tensorflow_datasets as tfds
except ImportError:  # the rest of the data layer works without it
    tfds = None

# Splits each dataset ships (TFDS split name -> reader split). Test splits have no ground truth
# (disp = valid = 0), and Scene Flow's test split is the FlyingThings3D TEST used for evaluation.
_WITH_TEST_SPLIT = ("sceneflow", "kitti2012", "kitti2015", "eth3d", "middeval3_F", "middeval3_H", "middeval3_Q")
_NOCC_DATASETS = ("eth3d", "middeval3_F", "middeval3_H", "middeval3_Q")
BUILDER_NAME = "selective_stereo"


def _config_name(dataset: str) -> str:
    # TFDS config names are lower case.
    return dataset.lower()


def _require_tfds() -> None:
    if tfds is None:
        raise DatasetError("tensorflow-datasets is not installed; run: pip install tensorflow-datasets array_record")


def splits_of(dataset: str) -> tuple[str, ...]:
    """The TFDS splits ``dataset`` can have: ``train`` (reader split ``training``) and, where the
    dataset ships one, ``test`` (reader split ``test``)."""
    return ("train", "test") if dataset in _WITH_TEST_SPLIT else ("train",)


def _example(sample: dict, with_nocc: bool) -> dict:
    example = {
        "name": sample["name"],
        "left_png": frame_io.encode_png(sample["left"]),
        "right_png": frame_io.encode_png(sample["right"]),
        "disp": sample["disp"],
        "valid": sample["valid"],
        "sparse": bool(sample["sparse"]),
    }
    if with_nocc:
        example["nocc"] = sample["nocc"]
    return example


if tfds is not None:

    class SelectiveStereo(tfds.core.GeneratorBasedBuilder):
        """One builder config per stereo dataset; the manual folder is the dataset's root."""

        VERSION = tfds.core.Version("1.0.0")
        RELEASE_NOTES = {"1.0.0": "Pairs as PNG bytes, disparity/valid(/nocc) as float32."}
        BUILDER_CONFIGS = [tfds.core.BuilderConfig(name=_config_name(name), description=name) for name in DATASET_NAMES]
        MANUAL_DOWNLOAD_INSTRUCTIONS = "Pass the dataset's own download folder (layouts in docs/datasets.md) as manual_dir."

        def __init__(self, *, splits: tuple[str, ...] = ("train",), **kwargs):
            self._splits = tuple(splits)
            super().__init__(**kwargs)

        def _dataset(self) -> str:
            return self.builder_config.description

        def _info(self):
            features = {
                "name": tfds.features.Text(),
                "left_png": tfds.features.Tensor(shape=(), dtype=np.object_),
                "right_png": tfds.features.Tensor(shape=(), dtype=np.object_),
                "disp": tfds.features.Tensor(shape=(None, None), dtype=np.float32, encoding="zlib"),
                "valid": tfds.features.Tensor(shape=(None, None), dtype=np.float32, encoding="zlib"),
                "sparse": tfds.features.Scalar(dtype=np.bool_),
            }
            if self._dataset() in _NOCC_DATASETS:
                features["nocc"] = tfds.features.Tensor(shape=(None, None), dtype=np.float32, encoding="zlib")
            return self.dataset_info_from_configs(features=tfds.features.FeaturesDict(features))

        def _split_generators(self, dl_manager):
            root = os.fspath(dl_manager.manual_dir)
            return {split: self._generate_examples(root, "training" if split == "train" else "test")
                    for split in self._splits}

        def _generate_examples(self, root: str, split: str):
            source = build_dataset(self._dataset(), root, split)
            with_nocc = self._dataset() in _NOCC_DATASETS
            for index in range(len(source)):
                yield index, _example(source[index], with_nocc)


def prepare(dataset: str, root: str, data_dir: str, splits: tuple[str, ...] = ("train",)) -> None:
    """Writes ``splits`` of ``dataset`` (a ``readers.DATASET_NAMES`` entry) from folder ``root`` to
    array_record under ``data_dir``, as TFDS dataset ``selective_stereo/<dataset lower-cased>``."""
    _require_tfds()
    if dataset not in DATASET_NAMES:
        raise DatasetError(f"unknown dataset {dataset!r}; known: {', '.join(DATASET_NAMES)}")
    unknown = sorted(set(splits) - set(splits_of(dataset)))
    if unknown:
        raise DatasetError(f"{dataset}: no split {', '.join(unknown)}; it has {', '.join(splits_of(dataset))}")
    # Built before TFDS starts, so a bad folder fails with the reader's message, not TFDS's.
    for split in splits:
        build_dataset(dataset, root, "training" if split == "train" else "test")
    builder = SelectiveStereo(config=_config_name(dataset), data_dir=data_dir, file_format="array_record",
                              splits=tuple(splits))
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=root))


class TfdsStereoSource:
    """Random-access source over a prepared split; decodes PNG bytes back to uint8 RGB."""

    def __init__(self, dataset: str, split: str, data_dir: str):
        _require_tfds()
        self.name = f"{BUILDER_NAME}/{_config_name(dataset)}"
        self.split = split
        try:
            self.records = tfds.data_source(self.name, split=split, data_dir=data_dir, download=False)
        except Exception as error:  # tfds raises several types for a missing/partial preparation
            raise DatasetError(
                f"{self.name}: no prepared split {split!r} under {data_dir} ({type(error).__name__}); "
                f"prepare it with: python -m selective_jax.data.tfds_builders --dataset {dataset} --root <folder> --data_dir {data_dir}"
            ) from None

    def __len__(self) -> int:
        return len(self.records)

    def __repr__(self) -> str:
        return f"TfdsStereoSource({self.name!r}, {self.split!r}, {len(self)} pairs)"

    def __getitem__(self, index: int) -> dict:
        record: dict[str, Any] = self.records[int(index)]
        what = f"{self.name}[{self.split}][{int(index)}]"
        name = record["name"]
        sample = {
            "name": name.decode() if isinstance(name, bytes) else str(name),
            "left": frame_io.decode_rgb_bytes(record["left_png"], what),
            "right": frame_io.decode_rgb_bytes(record["right_png"], what),
            "disp": np.asarray(record["disp"], np.float32),
            "valid": np.asarray(record["valid"], np.float32),
            "sparse": bool(record["sparse"]),
        }
        if "nocc" in record:
            sample["nocc"] = np.asarray(record["nocc"], np.float32)
        return sample


def data_source(dataset: str, split: str = "train", data_dir: str | None = None) -> TfdsStereoSource:
    """The prepared ``dataset`` split (``train``/``test``) as a source for ``pipeline.make_train_iterator``."""
    if data_dir is None:
        raise DatasetError("data_source needs the data_dir that prepare wrote to")
    return TfdsStereoSource(dataset, split, data_dir)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Prepare a stereo dataset folder as TFDS array_record.")
    parser.add_argument("--dataset", required=True, choices=DATASET_NAMES)
    parser.add_argument("--root", required=True, help="the dataset's download folder (docs/datasets.md)")
    parser.add_argument("--data_dir", required=True, help="TFDS data directory to write (local or gs://)")
    parser.add_argument("--splits", nargs="+", default=["train"], choices=["train", "test"],
                        help="test exists for sceneflow (FlyingThings3D TEST), KITTI, ETH3D and MiddEval3")
    args = parser.parse_args(argv)
    try:
        prepare(args.dataset, args.root, args.data_dir, tuple(args.splits))
    except DatasetError as error:
        raise SystemExit(f"error: {error}") from None
    source = data_source(args.dataset, "train", args.data_dir)
    print(f"prepared {source!r} under {args.data_dir}")


if __name__ == "__main__":
    main()
