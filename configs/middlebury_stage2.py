"""Middlebury stage 2 (paper Sec. 4.4): 100k steps, 384x768 crops, max_disp 768, from stage 1,
on CREStereo + InStereo2K x50 + CARLA x50 + Middlebury 2005..2021 x200 + MiddEval3 H and F
x200 + FallingThings x5.

    python train.py --config configs/middlebury_stage2.py:selective_igev --workdir runs/mb_stage2 \
        --config.init_from=runs/mb_stage1 --config.data.roots.middlebury=/data/Middlebury ...

The paper reports Middlebury test bad-2.0 2.51 % for Selective-IGEV (only IGEV was submitted).
"""

from configs import common


def get_config(model: str = "selective_igev"):
    return common.paper_recipe(
        model, "middlebury_stage2", init_from="runs/mb_stage1", validation="middeval3_H",
        validation_root_key="middlebury",
    )
