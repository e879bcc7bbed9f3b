"""Scene Flow pretraining of DLNR and Selective-DLNR (paper Tab. 5), DLNR's own recipe.

    python train.py --config configs/dlnr_sceneflow.py:selective_dlnr --workdir runs/dlnr_sceneflow \
        --config.data.roots.sceneflow=/data/SceneFlow

``:dlnr`` or ``:selective_dlnr``. DLNR's ``train.sh`` / ``train_stereo.py``: 200k steps,
batch 8, crops 384x736, 22 iterations, lr 2e-4 one-cycle, AdamW (weight decay 1e-5),
spatial scale (-0.2, 0.4), saturation (0, 1.4); it trains in mixed precision
(``--config.arch.dtype=bfloat16`` here). Supervision as RAFT-Stereo's (|gt| < 700).
Validation: FlyingThings3D TEST (finalpass). The paper reports Scene Flow test EPE 0.49
(DLNR) and 0.46 (Selective-DLNR) at 32 iterations; neither reports training time.
"""

from configs import common
from selective_jax.errors import ConfigError

DLNR_CROP = (384, 736)


def get_config(model: str = "selective_dlnr"):
    if model not in ("dlnr", "selective_dlnr"):
        raise ConfigError(f"this is DLNR's recipe: use :dlnr or :selective_dlnr (got {model!r}); configs/sceneflow.py takes any model")
    config = common.paper_recipe(
        model, "sceneflow", init_from="", validation="things_test", validation_root_key="sceneflow"
    )
    config.data.crop_size = DLNR_CROP
    return config
