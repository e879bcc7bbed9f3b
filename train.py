"""Train Selective-RAFT or Selective-IGEV.

    python train.py                                     # the smoke default, CPU, no download
    python train.py --config configs/sceneflow.py:selective_igev --workdir runs/sceneflow \
        --config.data.roots.sceneflow=/data/SceneFlow

The workdir is the unit of a run: starting again on it resumes from its newest checkpoint.
"""

from pathlib import Path

import jax
from absl import app, flags, logging
from ml_collections import config_flags

from selective_jax.training import trainer as training

_CONFIG = config_flags.DEFINE_config_file(
    "config", str(Path(__file__).parent / "configs" / "smoke.py"), "Training config file.", lock_config=True
)
_WORKDIR = flags.DEFINE_string("workdir", "runs/smoke", "Where checkpoints and logs go; resumed if present.")
_DISTRIBUTED = flags.DEFINE_bool("distributed", False, "Call jax.distributed.initialize() (multi-host).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if _DISTRIBUTED.value:
        jax.distributed.initialize()
    training.train_and_evaluate(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    flags.FLAGS.set_default("verbosity", logging.WARNING)  # orbax logs every save at INFO
    app.run(main)
