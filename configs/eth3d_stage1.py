"""ETH3D stage 1 (paper Sec. 4.4): 300k steps, 384x512 crops, from the Scene Flow model, on
TartanAir + Scene Flow + Sintel x50 + ETH3D x1000 + InStereo2K x100 + CREStereo x2.

    python train.py --config configs/eth3d_stage1.py:selective_igev --workdir runs/eth3d_stage1 \
        --config.init_from=sceneflow.msgpack --config.data.roots.eth3d=/data/ETH3D ...

(one ``--config.data.roots.<name>=DIR`` per dataset of the mixture: tartanair, sceneflow,
sintel, eth3d, instereo2k, crestereo). Stage 2 (configs/eth3d_stage2.py) continues from it.
The paper reports ETH3D test bad-1.0 1.23 % (Selective-IGEV), 1.69 % (Selective-RAFT).
"""

from configs import common


def get_config(model: str = "selective_igev"):
    return common.paper_recipe(
        model, "eth3d_stage1", init_from="runs/sceneflow", validation="eth3d", validation_root_key="eth3d"
    )
