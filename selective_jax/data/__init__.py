"""Stereo data: file decoding, dataset readers, augmentation, mixtures and pipelines.

Every sample is a dict with ``name`` (str), ``left``/``right`` uint8 (H, W, 3) RGB, ``disp``
float32 (H, W) positive disparity (0 where invalid), ``valid`` float32 (H, W) in {0, 1} and
``sparse`` (bool: trained with the sparse augmentor); ETH3D and MiddEval3 samples add ``nocc``
float32 (H, W). Modules: ``frame_io`` (files), ``readers`` (``build_dataset``), ``synthetic``
(``make_pair``, ``SyntheticStereo``), ``augment``, ``mixtures`` (``build_mixture``),
``pipeline`` (``make_train_iterator``), ``tfds_builders`` (array_record preparation). Layouts
and commands: docs/datasets.md.
"""

from selective_jax.errors import DatasetError

__all__ = ["DatasetError"]
