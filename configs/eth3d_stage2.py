"""ETH3D stage 2 (paper Sec. 4.4): 90k steps from stage 1 on ETH3D x1000 + InStereo2K x10 +
CREStereo, at the default crop (320x736 IGEV, 320x720 RAFT).

    python train.py --config configs/eth3d_stage2.py:selective_igev --workdir runs/eth3d_stage2 \
        --config.init_from=runs/eth3d_stage1 --config.data.roots.eth3d=/data/ETH3D ...

The paper's ETH3D numbers (bad-1.0 1.23 % Selective-IGEV) are after this stage.
"""

from configs import common


def get_config(model: str = "selective_igev"):
    return common.paper_recipe(
        model, "eth3d_stage2", init_from="runs/eth3d_stage1", validation="eth3d", validation_root_key="eth3d"
    )
