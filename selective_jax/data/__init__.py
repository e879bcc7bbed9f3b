"""Stereo data: file decoding, dataset readers, augmentation, mixtures and pipelines.

Every sample is a dict with ``left``/``right`` uint8 (H, W, 3) RGB, ``disp`` float32
(H, W) positive disparity (0 where invalid), ``valid`` float32 (H, W) in {0, 1} and a
``name`` string; ETH3D and MiddEval3 training samples add ``nocc`` float32 (H, W).
"""

from selective_jax.data.errors import DatasetError

__all__ = ["DatasetError"]
