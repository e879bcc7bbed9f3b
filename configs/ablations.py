"""The paper's ablations of Selective-RAFT on Scene Flow (Sec. 4.3, Tab. 1 and 7), one
config each, named after the model it trains (``python -m selective_jax.models``):

    python train.py --config configs/ablations.py:selective_raft_sum --workdir runs/sru_sum \
        --config.data.roots.sceneflow=/data/SceneFlow
    python eval.py --checkpoint runs/sru_sum --config configs/ablations.py:selective_raft_sum \
        --dataset sceneflow --root /data/SceneFlow --iters 32

| config                    | ablation                                             | paper (Scene Flow test, 32 it.) |
| ------------------------- | ---------------------------------------------------- | ------------------------------- |
| `selective_raft_sum`      | SRU, branches summed, no CSA (Tab. 1 "SRU")          | EPE 0.50 px, >1px 5.38 %        |
| `selective_raft_contrary` | SRU + CSA with inverted weights (Tab. 1 "Contrary")  | EPE 0.50 px, >1px 5.58 %        |
| `selective_raft_k1_sep5`  | 1x1 + separable 1x5/5x1 branches (Tab. 7)            | EPE 0.48 px, >1px 5.41 %        |
| `selective_raft_k3_sep5`  | 3x3 + separable 1x5/5x1 branches (Tab. 7)            | EPE 0.48 px, >1px 5.30 %        |

Each is Selective-RAFT's Scene Flow recipe (configs/sceneflow.py: 200k steps, batch 8,
320x720 crops, 22 iterations), so that only the ablated slot differs from the full model
(EPE 0.47 px, >1px 5.32 %) and from RAFT-Stereo (``configs/sceneflow.py:raft_stereo``, EPE
0.53 px, >1px 6.08 %). docs/paper_tables.md has every table's commands.
"""

from configs import sceneflow

ABLATIONS = ("selective_raft_sum", "selective_raft_contrary", "selective_raft_k1_sep5", "selective_raft_k3_sep5")


def get_config(model: str):
    if model not in ABLATIONS:
        raise ValueError(f"configs/ablations.py:MODEL takes one of {', '.join(ABLATIONS)}, got {model!r}")
    return sceneflow.get_config(model)
