"""Multi-host set-up: which processes make up a run, from flags or the environment.

``train.py --distributed`` calls :func:`initialize` before JAX touches a device. With
``--coordinator HOST:PORT --num_processes N --process_id I`` (or the environment variables
of :data:`ENVIRONMENT`) it names the cluster itself, as on plain hosts; without them JAX
detects it (Cloud TPU, SLURM, Open MPI).
"""

from __future__ import annotations

import os
import sys
from typing import Mapping, MutableMapping, NoReturn

import jax

from selective_jax.errors import ConfigError
from selective_jax.inference import default_xla_flag

# What each flag falls back to; JAX itself reads only JAX_COORDINATOR_ADDRESS.
ENVIRONMENT = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
               "process_id": "JAX_PROCESS_ID"}

CPU_COLLECTIVE_TIMEOUT_FLAG = "--xla_cpu_collective_call_terminate_timeout_seconds=600"


def allow_slow_cpu_collectives(environ: MutableMapping[str, str] = os.environ) -> None:
    """Let a CPU device wait up to 10 minutes at a collective for the other devices of its
    process (``--xla_force_host_platform_device_count``) instead of XLA's 40 s, after which
    XLA aborts the process. The devices share one pool of threads (as many as the cores),
    each device's thread held at a collective until every device has reached it: on a busy
    host the device it waits for can have that long without a core. A choice in
    ``XLA_FLAGS`` stands; other backends ignore the flag. Call it before JAX starts its
    backend."""
    default_xla_flag(CPU_COLLECTIVE_TIMEOUT_FLAG, environ)


def cluster_options(
    coordinator: str | None,
    num_processes: int | None,
    process_id: int | None,
    environ: Mapping[str, str] = os.environ,
) -> dict:
    """``jax.distributed.initialize``'s cluster arguments: all three given (flag, else
    environment variable) or none (auto-detection). A half-named cluster would make JAX
    auto-detect the rest, or wait for processes that never come."""
    given = {"coordinator": coordinator, "num_processes": num_processes, "process_id": process_id}
    for name, variable in ENVIRONMENT.items():
        if given[name] is None and environ.get(variable):
            given[name] = environ[variable]
    missing = [f"--{name}" for name, value in given.items() if value is None]
    if len(missing) == len(given):
        return {}
    if missing:
        raise ConfigError(
            f"--distributed names its cluster with --coordinator, --num_processes and --process_id together "
            f"(or {', '.join(ENVIRONMENT.values())}); {', '.join(missing)} missing. Give none to auto-detect it"
        )
    host, _, port = str(given["coordinator"]).rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--coordinator must be HOST:PORT (process 0's address), got {given['coordinator']!r}")
    count, index = _integer("num_processes", given["num_processes"]), _integer("process_id", given["process_id"])
    if count < 1 or not 0 <= index < count:
        raise ConfigError(f"--process_id must lie in [0, --num_processes={count}), got {index}")
    return {"coordinator_address": str(given["coordinator"]), "num_processes": count, "process_id": index}


def initialize(options: Mapping[str, object], heartbeat_timeout: int) -> None:
    """Join the run. A process that stops answering for ``heartbeat_timeout`` seconds is
    taken for dead, and every other process then stops with an error instead of waiting
    in a collective for ever."""
    # Cross-process collectives on CPU: recent JAX's default, older releases had none.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(**options, heartbeat_timeout_seconds=heartbeat_timeout)
    except ValueError as error:  # auto-detection found no cluster: "coordinator_address should be defined."
        if options:
            raise
        raise ConfigError(
            f"--distributed found no cluster to join ({error}): outside a Cloud TPU, SLURM or Open MPI job, "
            f"name it with --coordinator HOST:PORT --num_processes N --process_id I"
        ) from None


def failure_message(error: BaseException, workdir: str) -> str:
    """One line for a process of a multi-process run that stopped on ``error``: a process
    that died shows up in the others as a failed collective (Gloo: "Connection closed by
    peer") or as this process's own failure."""
    first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
    return (f"process {jax.process_index()} of {jax.process_count()} stopped: {first_line}. If another "
            f"process died, start every process again with the same command: training resumes from the "
            f"newest checkpoint in {workdir}")


def exit_now(code: int) -> NoReturn:
    """Leave a multi-process run at once. A normal exit waits in JAX's shutdown barrier for
    every other process, which a process that died never reaches: the wait would end only
    in an abort, and the processes still running would hang in their next collective until
    then, instead of failing on this one's closed connections."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _integer(name: str, value: object) -> int:
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"--{name} must be an integer, got {value!r}") from None
