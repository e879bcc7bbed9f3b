"""Train Selective-RAFT or Selective-IGEV.

    python train.py                                     # the smoke default, CPU, no download
    python train.py --config configs/sceneflow.py:selective_igev --workdir runs/sceneflow \
        --config.data.roots.sceneflow=/data/SceneFlow

The workdir is the unit of a run: starting again on it resumes from its newest checkpoint.
Multi-host (README, "Multi-host training"): the same command on every host with
``--distributed``, and on plain hosts ``--coordinator HOST:PORT --num_processes N --process_id I``.
"""

import sys
from pathlib import Path

from absl import app, flags, logging
from ml_collections import config_flags

from selective_jax.errors import UserError
from selective_jax.training import distributed
from selective_jax.training import trainer as training

_CONFIG = config_flags.DEFINE_config_file(
    "config", str(Path(__file__).parent / "configs" / "smoke.py"), "Training config file.", lock_config=True
)
_WORKDIR = flags.DEFINE_string("workdir", "runs/smoke", "Where checkpoints and logs go; resumed if present.")
_DISTRIBUTED = flags.DEFINE_bool(
    "distributed", False, "Multi-host: join the other processes (jax.distributed.initialize) before training."
)
_COORDINATOR = flags.DEFINE_string(
    "coordinator", None, "With --distributed: process 0's HOST:PORT (else $JAX_COORDINATOR_ADDRESS, else auto-detected)."
)
_NUM_PROCESSES = flags.DEFINE_integer(
    "num_processes", None, "With --distributed: how many processes (else $JAX_NUM_PROCESSES, else auto-detected)."
)
_PROCESS_ID = flags.DEFINE_integer(
    "process_id", None, "With --distributed: this process's index (else $JAX_PROCESS_ID, else auto-detected)."
)
_HEARTBEAT_TIMEOUT = flags.DEFINE_integer(
    "heartbeat_timeout", 100, "With --distributed: seconds of silence after which a process counts as dead "
    "and every other one stops with an error."
)


def main(argv) -> int:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    try:
        cluster = (_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
        if _DISTRIBUTED.value:
            distributed.initialize(distributed.cluster_options(*cluster), _HEARTBEAT_TIMEOUT.value)
        elif any(value is not None for value in cluster):
            raise UserError("--coordinator, --num_processes and --process_id need --distributed")
        training.train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    flags.FLAGS.set_default("verbosity", logging.WARNING)  # orbax logs every save at INFO
    app.run(main)
