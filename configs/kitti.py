"""KITTI fine-tuning (paper Sec. 4.4): 50k steps from the Scene Flow model on KITTI 2012 + 2015.

    python train.py --config configs/kitti.py:selective_igev --workdir runs/kitti \
        --config.init_from=sceneflow.msgpack \
        --config.data.roots.kitti2012=/data/kitti/2012 --config.data.roots.kitti2015=/data/kitti/2015

``init_from`` takes a converted official ``sceneflow.pth`` or the Scene Flow run's workdir.
The paper reports on the KITTI 2015 test server D1-all 1.55 % (Selective-IGEV) and 1.63 %
(Selective-RAFT), and on KITTI 2012 3-noc 1.07 % / 1.10 %.
"""

from configs import common


def get_config(model: str = "selective_igev"):
    return common.paper_recipe(
        model, "kitti", init_from="runs/sceneflow", validation="kitti2015", validation_root_key="kitti2015"
    )
