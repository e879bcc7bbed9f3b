"""Multi-host training with real processes: two JAX processes on this machine (CPU, one
device each, the coordinator on localhost) train as one process with two devices does,
stop with an error when the other dies, and resume exactly once both are started again.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from selective_jax.errors import ConfigError
from selective_jax.training import distributed, host_memory

ROOT = Path(__file__).parents[1]
STEPS = 6
# The smoke model with one recurrent level and one correlation level, 6 steps of a global
# batch of 2, a checkpoint every 2 steps, 2 validation pairs: every process compiles its
# programs itself (XLA's cache keys differ by process), and compiling dominates.
RUN = [f"--config.num_steps={STEPS}", "--config.checkpoint_every=2", "--config.log_every=2",
       "--config.batch_size=2", "--config.train_iters=2", "--config.valid_iters=1",
       "--config.data.num_pairs=40", "--config.data.crop_size=32,64", "--config.validation.num_pairs=2",
       "--config.validation.height=32", "--config.validation.width=64",
       "--config.arch.corr_radius=2", "--config.arch.n_gru_layers=1", "--config.arch.corr_levels=1"]
# The processes compile without LLVM's optimisations, as the whole suite does
# (``tests/conftest.py``, inherited through the environment): every run a test compares
# compiles alike.
RUN_TIMEOUT = 300  # seconds for one run: a hang fails this test, not the suite
DEATH_NOTICED = 60  # seconds the survivor may take to stop once the other process is killed
EPE_LINE = re.compile(r"validation EPE before training .*?(?=; workdir)")


class Processes:
    """``train.py`` processes with their output in files (a full pipe would block them);
    whatever is still running at the end of the test is killed."""

    def __init__(self, logs: Path):
        self.logs = logs
        self.running: list[subprocess.Popen] = []
        logs.mkdir()

    def start(self, name: str, workdir: Path, *flags: str, devices: int = 1) -> subprocess.Popen:
        xla_flags = f"--xla_force_host_platform_device_count={devices}" if devices > 1 else ""
        with open(self.logs / f"{name}.out", "w") as out, open(self.logs / f"{name}.err", "w") as err:
            process = subprocess.Popen([sys.executable, "train.py", "--workdir", str(workdir), *RUN, *flags],
                                       cwd=ROOT, env=dict(os.environ, XLA_FLAGS=xla_flags), stdout=out, stderr=err)
        self.running.append(process)
        return process

    def start_pair(self, name: str, workdir: Path) -> list[subprocess.Popen]:
        cluster = ["--distributed", f"--coordinator=localhost:{_free_port()}", "--num_processes=2",
                   "--heartbeat_timeout=10"]
        return [self.start(f"{name}.{i}", workdir, *cluster, f"--process_id={i}") for i in range(2)]

    def output(self, name: str) -> tuple[str, str]:
        return (self.logs / f"{name}.out").read_text(), (self.logs / f"{name}.err").read_text()

    def finish(self, name: str, process: subprocess.Popen) -> str:
        """Wait for a run that must succeed; its stdout."""
        try:
            process.wait(timeout=RUN_TIMEOUT)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{name} still runs after {RUN_TIMEOUT} s")
        out, err = self.output(name)
        assert process.returncode == 0, f"{name} exited {process.returncode}:\n{err[-3000:]}"
        return out

    def kill_all(self):
        for process in self.running:
            if process.poll() is None:
                process.kill()
                process.wait()


@pytest.fixture
def processes(tmp_path):
    launched = Processes(tmp_path / "logs")
    yield launched
    launched.kill_all()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


def _final_state(workdir: Path) -> dict:
    """The last checkpoint's train state as host arrays (no devices or template needed)."""
    path = workdir.absolute() / "checkpoints" / str(STEPS) / "state"
    checkpointer = ocp.PyTreeCheckpointer()
    tree = checkpointer.metadata(path).item_metadata.tree
    as_numpy = jax.tree_util.tree_map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
    return checkpointer.restore(path, args=ocp.args.PyTreeRestore(restore_args=as_numpy))


def _wait_for(condition, seconds: float, running: list[subprocess.Popen], what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert all(p.poll() is None for p in running), f"a process stopped before {what}"
        assert time.monotonic() < deadline, f"no {what} after {seconds} s"
        time.sleep(0.05)


def test_two_processes_train_as_one_with_two_devices_and_resume_after_a_kill(tmp_path, processes):
    """Same global batches (GlobalBatchSampler), so the same result to float32 rounding and
    the same printed validation EPE; process 1 killed after the first checkpoint, process 0
    stops: with a one-line error where it was in a collective, or terminated by JAX's
    coordination service (SIGABRT, after --heartbeat_timeout) where it waited in one of
    orbax's barriers, which only the heartbeats unblock; both restarted resume to the
    uninterrupted run's state bit for bit. (On XLA:CPU two processes give the one-process
    state bit for bit, so that run is the uninterrupted reference for both claims: one
    two-process run less to compile.)"""
    one, two = tmp_path / "one_process", tmp_path / "two_processes"
    started = time.perf_counter()
    single = processes.start("one", one, devices=2)  # beside the pair: the CPUs idle while processes wait
    pair = processes.start_pair("killed", two)
    _wait_for(lambda: (two / "checkpoints" / "2").is_dir(), RUN_TIMEOUT, pair, "first checkpoint")
    pair[1].send_signal(signal.SIGKILL)
    killed = time.perf_counter()
    try:
        pair[0].wait(timeout=DEATH_NOTICED)
    except subprocess.TimeoutExpired:
        pytest.fail(f"process 0 still runs {DEATH_NOTICED} s after process 1 was killed")
    noticed = time.perf_counter() - killed
    assert pair[1].wait() == -signal.SIGKILL
    _, err = processes.output("killed.0")
    if pair[0].returncode == -signal.SIGABRT:  # waiting in a barrier: only the heartbeats tell
        assert "JAX distributed service detected fatal errors" in err, err[-3000:]
    else:  # in a collective: Gloo's closed connection, our one line
        assert pair[0].returncode == 1, err[-3000:]
        last_line = err.strip().splitlines()[-1]
        assert last_line.startswith("error: process 0 of 2 stopped: ") and "start every process again" in last_line, \
            err[-3000:]

    restart = time.perf_counter()
    pair = processes.start_pair("restarted", two)  # while the one process may still run
    one_out = processes.finish("one", single)
    one_seconds = time.perf_counter() - started
    two_out, ones_out = (processes.finish(f"restarted.{i}", p) for i, p in enumerate(pair))
    two_seconds = time.perf_counter() - restart

    assert re.search(rf"steps [1-9]\d*\.\.{STEPS}", two_out), two_out  # resumed, not started over
    assert EPE_LINE.search(two_out).group() == EPE_LINE.search(one_out).group()
    # Only process 0 prints, logs and shows progress.
    ones_err = processes.output("restarted.1")[1]
    assert "validation" not in ones_out and "%|" not in ones_err, ones_err[-3000:]
    assert ("host memory: jemalloc" in two_out) is (host_memory.jemalloc_library() is not None), two_out
    assert "host memory" not in ones_out
    assert not re.search(r"^[IW]\d{4} ", ones_err, re.MULTILINE), ones_err[-3000:]
    # One checkpoint per step, written together: each process saved its own data iterator.
    data = two / "checkpoints" / str(STEPS) / "data"
    assert sorted(p.name for p in data.glob("*.json")) == ["process_0-of-2.json", "process_1-of-2.json"]

    expected, resumed = _final_state(one), _final_state(two)
    pairs = list(zip(jax.tree_util.tree_leaves(expected["params"]), jax.tree_util.tree_leaves(resumed["params"])))
    gap = max(float(np.max(np.abs(a - b))) for a, b in pairs)
    print(f"one process, two devices: {one_seconds:.0f} s; two processes: {killed - started:.0f} s until the kill, "
          f"{two_seconds:.0f} s restarted (all beside each other); process 0 stopped {noticed:.1f} s after the kill; "
          f"largest parameter gap {gap:g}")
    for a, b in pairs:
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    assert jax.tree_util.tree_structure(expected) == jax.tree_util.tree_structure(resumed)
    for a, b in zip(jax.tree_util.tree_leaves(expected), jax.tree_util.tree_leaves(resumed)):
        np.testing.assert_array_equal(b, a)


def test_the_cluster_is_named_in_full_or_not_at_all():
    assert distributed.cluster_options(None, None, None, environ={}) == {}
    assert distributed.cluster_options("10.0.0.1:1234", 4, 3, environ={}) == {
        "coordinator_address": "10.0.0.1:1234", "num_processes": 4, "process_id": 3}
    from_environment = {"JAX_COORDINATOR_ADDRESS": "host:99", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"}
    assert distributed.cluster_options(None, None, 1, environ=from_environment) == {
        "coordinator_address": "host:99", "num_processes": 2, "process_id": 1}
    for arguments, message in [
        (("host:1234", None, 0), "--num_processes missing"),
        ((None, 2, None), "--coordinator, --process_id missing"),
        (("host", 2, 0), "HOST:PORT"),
        (("host:0", 2, 0), "HOST:PORT"),
        (("host:1234", 2, 2), r"--process_id must lie in \[0, --num_processes=2\), got 2"),
        (("host:1234", 0, 0), r"--process_id must lie in \[0, --num_processes=0\)"),
    ]:
        with pytest.raises(ConfigError, match=message):
            distributed.cluster_options(*arguments, environ={})
    with pytest.raises(ConfigError, match="--num_processes must be an integer, got 'two'"):
        distributed.cluster_options(None, None, None, environ={**from_environment, "JAX_NUM_PROCESSES": "two"})


def test_train_without_a_cluster_to_join_says_so_in_one_line():
    """Not a Cloud TPU, SLURM or Open MPI job and no --coordinator: JAX's auto-detection
    finds nothing (a fresh process: joining must come before JAX's first computation)."""
    environ = {key: value for key, value in os.environ.items()
               if not key.startswith(("SLURM_", "OMPI_", "PMI_", "JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"))}
    result = subprocess.run([sys.executable, "train.py", "--distributed"], cwd=ROOT, env=environ,
                            capture_output=True, text=True, timeout=RUN_TIMEOUT)
    assert result.returncode == 2, result.stderr[-3000:]
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --distributed found no cluster to join "), lines
