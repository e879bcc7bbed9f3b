"""Middlebury stage 1 (paper Sec. 4.4): 200k steps, 384x512 crops, from the Scene Flow model,
on TartanAir + Scene Flow + FallingThings + InStereo2K x50 + CARLA x50 + CREStereo +
Middlebury 2005/2006/2014/2021 x200 + MiddEval3-H x200.

    python train.py --config configs/middlebury_stage1.py:selective_igev --workdir runs/mb_stage1 \
        --config.init_from=sceneflow.msgpack --config.data.roots.middlebury=/data/Middlebury ...

Stage 2 (configs/middlebury_stage2.py) continues from it.
"""

from configs import common


def get_config(model: str = "selective_igev"):
    return common.paper_recipe(
        model, "middlebury_stage1", init_from="runs/sceneflow", validation="middeval3_H",
        validation_root_key="middlebury",
    )
