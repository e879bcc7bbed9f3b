"""What every training config shares: the official recipe's defaults.

Each config file in this folder is one experiment; its docstring gives the command,
what the paper reports for it and the result it should reach. ``recipe`` fills in the
official ``train_stereo.py`` defaults, which the files then change where the paper's
recipe does.
"""

from __future__ import annotations

import ml_collections

from selective_jax.data.mixtures import get_recipe
from selective_jax.models.registry import get_model_spec

# The official crop for Scene Flow pretraining differs by family (train_stereo.py defaults).
SCENEFLOW_CROP = {"raft": (320, 720), "igev": (320, 736)}


def paper_recipe(
    model: str,
    mixture: str,
    *,
    init_from: str,
    validation: str,
    validation_root_key: str,
    arch: dict | None = None,
) -> ml_collections.ConfigDict:
    """A training stage of the paper: steps, crop and mixture from the official recipe."""
    stage = get_recipe(mixture)
    arch = dict(arch or {})
    if stage.max_disp is not None and get_model_spec(model).family.name == "igev":
        arch["max_disp"] = stage.max_disp  # the geometry volume's range (--max_disp)
    config = recipe(
        model,
        source=mixture,
        num_steps=stage.num_steps,
        crop_size=stage.crop_size,
        init_from=init_from,
        validation=validation,
        arch=arch,
    )
    config.batch_size = stage.batch_size
    config.validation.root_key = validation_root_key
    return config


def recipe(
    model: str,
    *,
    source: str,
    num_steps: int,
    crop_size: tuple[int, int] | None = None,
    init_from: str = "",
    validation: str = "synthetic",
    validation_split: str = "",
    arch: dict | None = None,
) -> ml_collections.ConfigDict:
    """The official ``train_stereo.py`` defaults with the given stage, for any registered
    model (``python -m selective_jax.models``)."""
    family = get_model_spec(model).family.name
    config = ml_collections.ConfigDict()
    config.model = model
    config.arch = ml_collections.ConfigDict(arch or {})
    config.seed = 1234
    config.batch_size = 8  # global, split over every device
    config.num_steps = num_steps
    config.lr = 2e-4
    config.weight_decay = 1e-5
    config.clip_norm = 1.0
    config.train_iters = 22
    config.valid_iters = 32
    # Pixels with |gt| >= max_disp are not supervised; 0: the official training's bound
    # (Selective-RAFT 192 px, RAFT-Stereo 700, the IGEV family its arch max_disp).
    config.max_disp = 0.0
    config.init_from = init_from  # converted checkpoint, official .pth or a workdir
    # Selective-IGEV from scratch: an ImageNet mobilenetv2_100 state dict (.pth, timm names).
    config.init_backbone = ""

    config.data = ml_collections.ConfigDict()
    config.data.source = source  # a mixture recipe of selective_jax.data.mixtures, or "synthetic"
    config.data.roots = ml_collections.ConfigDict()  # dataset name -> folder
    config.data.crop_size = crop_size or SCENEFLOW_CROP[family]
    config.data.augment = "auto"  # each dataset's own augmentor, as the official mixtures
    config.data.spatial_scale = (-0.2, 0.4)
    config.data.saturation_range = (0.0, 1.4)
    config.data.gamma = (1.0, 1.0, 1.0, 1.0)
    config.data.yjitter = True
    config.data.worker_count = 4
    # Only for source == "synthetic".
    config.data.num_pairs = 0
    config.data.height = 0
    config.data.width = 0
    config.data.max_disp = 64.0

    config.validation = ml_collections.ConfigDict()
    config.validation.dataset = validation
    config.validation.root = ""  # empty: data.roots[validation.root_key]
    config.validation.root_key = ""
    config.validation.split = validation_split
    config.validation.num_pairs = 0  # 0: all of them
    config.validation.height = 0
    config.validation.width = 0

    config.log_every = 100
    config.checkpoint_every = 10_000
    config.keep_checkpoints = 3
    config.eval_every = 10_000
    # Resuming a workdir with another recipe than its config.json is refused unless True
    # (the changes are recorded in config_history.json); another network always is.
    config.allow_changes = False
    return config
