"""The embedded default: a tiny Selective-RAFT trained on synthetic pairs, on CPU.

    python train.py                      # same as --config configs/smoke.py

Nothing to download. It prints the held-out end-point error before and after
training; training should at least halve it (measured on a 2-core CPU shared with other
jobs: 300 steps took it from 6.57 px to 1.04 px in about 9 minutes; these 150 steps
take about half that).
"""

from configs import common


def get_config(model: str = "selective_raft"):
    config = common.recipe(
        model,
        source="synthetic",
        num_steps=150,
        crop_size=(64, 96),
        arch={
            "hidden_dim": 32,
            "n_gru_layers": 2,
            "corr_levels": 2,
            "corr_radius": 3,
            "encoder_dims": (32, 48, 64),
            "feature_dim": 64,
        },
    )
    config.batch_size = 4
    config.lr = 1e-3
    config.train_iters = 6
    config.valid_iters = 12
    config.data.augment = None  # crops only: the synthetic pairs are already varied
    config.data.num_pairs = 2_000
    config.data.height = 80
    config.data.width = 128
    config.data.max_disp = 24.0
    config.data.worker_count = 0
    config.validation.num_pairs = 16
    config.validation.height = 64
    config.validation.width = 96
    config.log_every = 25
    config.checkpoint_every = 50
    config.eval_every = 0
    return config
