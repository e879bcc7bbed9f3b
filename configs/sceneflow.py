"""Scene Flow pretraining (paper Sec. 4.1): 200k steps, batch 8, 22 iterations.

    python train.py --config configs/sceneflow.py:selective_igev --workdir runs/sceneflow \
        --config.data.roots.sceneflow=/data/SceneFlow

Any registered model (``:MODEL``; ``python -m selective_jax.models``): crops 320x736 for the
IGEV family and 320x720 for the RAFT family (``:selective_raft``, ``:raft_stereo``),
lr 2e-4 one-cycle, AdamW (weight decay 1e-5), gradients clipped to norm 1. Validation:
FlyingThings3D TEST (finalpass). The paper trains on RTX 3090 GPUs (the official
code uses 4 with DataParallel; the paper gives no time). It reports Scene Flow test
EPE 0.44 (Selective-IGEV) and 0.47 (Selective-RAFT) at 32 iterations.
"""

from configs import common


def get_config(model: str = "selective_igev"):
    return common.paper_recipe(
        model, "sceneflow", init_from="", validation="things_test", validation_root_key="sceneflow"
    )
