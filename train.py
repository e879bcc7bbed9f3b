"""Train Selective-RAFT or Selective-IGEV.

    python train.py                                     # the smoke default, CPU, no download
    python train.py --config configs/sceneflow.py:selective_igev --workdir runs/sceneflow \
        --config.data.roots.sceneflow=/data/SceneFlow

The workdir is the unit of a run: starting again on it resumes from its newest checkpoint.
On the CPU it runs itself on jemalloc where that is installed (``apt-get install libjemalloc2``;
``SELECTIVE_JAX_ALLOCATOR=system`` opts out): ``selective_jax/training/host_memory.py``.
Multi-host (README, "Multi-host training"): the same command on every host with
``--distributed``, and on plain hosts ``--coordinator HOST:PORT --num_processes N --process_id I``.
"""

import sys
import traceback
from pathlib import Path

import jax
from absl import app, flags, logging
from ml_collections import config_flags

from selective_jax.errors import UserError
from selective_jax.inference import prefer_memory_scheduler
from selective_jax.training import distributed, host_memory
from selective_jax.training import trainer as training

# Bad flags are one ``error:`` line and exit status 2 (absl exits 1 with a usage hint, and
# config_flags raises a traceback for an unknown config key, or a config file that does
# not load when it is first used).
_FLAG_ERRORS = (flags.Error, AttributeError, OSError)


def _flag_problem(error: Exception) -> str:
    message = error
    while isinstance(message, BaseException) and message.args:  # AttributeError(KeyError(text))
        message = message.args[0]
    lines = [line.strip() for line in str(message).splitlines() if line.strip()]
    if isinstance(error, AttributeError):  # config_flags: --config.KEY names no key of the config
        hints = " ".join(lines[1:])
        return f"the config has no key {lines[0].strip(chr(39))!r}{f' ({hints})' if hints else ''}: check the --config.KEY flags"
    if isinstance(error, OSError):
        return f"--config: {lines[-1]}; give a config file such as configs/smoke.py"
    # A config file that raises: its message is the last line of the traceback absl quotes.
    return lines[0] if len(lines) == 1 else f"{lines[0]} {lines[-1]}"


def _refuse(error: Exception):
    print(f"error: {_flag_problem(error)}", file=sys.stderr)
    sys.exit(2)


try:  # without --config, the default config and its --config.KEY overrides load here
    _CONFIG = config_flags.DEFINE_config_file(
        "config", str(Path(__file__).parent / "configs" / "smoke.py"), "Training config file.", lock_config=True
    )
except _FLAG_ERRORS as error:
    _refuse(error)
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
    # With the per-tap kernel gradients (layers.conv2d) XLA:CPU's concurrency-optimised
    # schedule plans a Selective-RAFT step at 2.8x the memory (14.3 vs 5.1 GiB at 320x736).
    prefer_memory_scheduler()
    distributed.allow_slow_cpu_collectives()
    quiet = not flags.FLAGS["verbosity"].present
    if quiet:
        logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
    processes = 1
    try:
        cluster = (_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
        if _DISTRIBUTED.value:
            distributed.initialize(distributed.cluster_options(*cluster), _HEARTBEAT_TIMEOUT.value)
            processes = jax.process_count()
            if quiet and jax.process_index() > 0:
                logging.set_verbosity(logging.ERROR)  # only process 0 logs; every one reports errors
        elif any(value is not None for value in cluster):
            raise UserError("--coordinator, --num_processes and --process_id need --distributed")
        note = host_memory.allocator_note()
        if note and jax.process_index() == 0:
            print(note, flush=True)
        training.train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        code = 2
    except Exception as error:
        if processes == 1:
            raise
        traceback.print_exc()
        print(f"error: {distributed.failure_message(error, _WORKDIR.value)}", file=sys.stderr)
        code = 1
    else:
        return 0
    if processes > 1:
        distributed.exit_now(code)
    return code


def parse_flags(argv: list[str]) -> list[str]:
    """absl's flag parsing, every bad flag refused in one line (``_FLAG_ERRORS``)."""
    try:
        remaining = flags.FLAGS(argv)
        _CONFIG.value.get("model")  # a config file that did not load raises when first used
    except _FLAG_ERRORS as error:
        _refuse(error)
    return remaining


if __name__ == "__main__":
    try:  # before JAX starts its backend: the process may start again on jemalloc
        host_memory.run_training_on_jemalloc()
    except UserError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    app.run(main, flags_parser=parse_flags)
