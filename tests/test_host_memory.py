"""The CPU training process on jemalloc keeping freed pages (``training/host_memory.py``):
when it starts itself again, in what environment, and that the process started again runs
on jemalloc with synchronous dispatch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from selective_jax.errors import UserError
from selective_jax.training import host_memory

ROOT = Path(__file__).parents[1]
JEMALLOC = "libjemalloc.so.2"


def test_a_cpu_process_starts_again_preloading_jemalloc_that_keeps_freed_pages():
    environ = {"PATH": "/usr/bin", "LD_PRELOAD": "libother.so"}
    started = host_memory.jemalloc_environment(environ, JEMALLOC, accelerator=False)
    assert started == {"PATH": "/usr/bin", "LD_PRELOAD": f"{JEMALLOC} libother.so",
                       "MALLOC_CONF": "dirty_decay_ms:-1,muzzy_decay_ms:-1", host_memory.RESTARTED_VARIABLE: "1"}
    assert host_memory.jemalloc_environment({}, JEMALLOC, accelerator=False)["LD_PRELOAD"] == JEMALLOC
    # A configuration of the user's own stands.
    own = host_memory.jemalloc_environment({"MALLOC_CONF": "narenas:4"}, JEMALLOC, accelerator=False)
    assert own["MALLOC_CONF"] == "narenas:4"


@pytest.mark.parametrize("environ, jemalloc, accelerator", [
    ({}, JEMALLOC, True),  # GPUs and TPUs: their buffers are not the C heap's
    ({}, None, False),  # not installed
    ({"SELECTIVE_JAX_ALLOCATOR": "system"}, JEMALLOC, False),
    ({host_memory.RESTARTED_VARIABLE: "1"}, JEMALLOC, False),  # started again once: never twice
])
def test_a_process_runs_on_as_it_is_on_an_accelerator_without_jemalloc_or_when_told(environ, jemalloc, accelerator):
    assert host_memory.jemalloc_environment(environ, jemalloc, accelerator) is None


def test_an_unknown_allocator_choice_is_refused_with_the_choices():
    with pytest.raises(UserError, match=r"SELECTIVE_JAX_ALLOCATOR='tcmalloc': give one of jemalloc, system"):
        host_memory.jemalloc_environment({"SELECTIVE_JAX_ALLOCATOR": "tcmalloc"}, JEMALLOC, accelerator=False)


@pytest.mark.parametrize("platforms, accelerator", [("cpu", False), ("cpu,cuda", False), ("cuda", True), ("tpu,cpu", True)])
def test_jax_platforms_tells_whether_an_accelerator_runs_the_step(platforms, accelerator):
    assert host_memory.accelerator_expected({"JAX_PLATFORMS": platforms}) is accelerator


# Also: the resident memory (GiB) that 1.25 GiB of numpy arrays leave once freed, and once
# the heap's free memory is released.
PROBE = """
import json, os, sys
from selective_jax.training import host_memory
host_memory.run_training_on_jemalloc()
import jax, numpy as np
from selective_jax.inference import release_freed_host_memory
def resident(): return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30
base = resident()
arrays = [np.ones(2**24) for _ in range(10)]
del arrays
kept = resident() - base
release_freed_host_memory()
print(json.dumps({"argv": sys.argv[1:], "jemalloc": host_memory.running_on_jemalloc(),
                  "async_dispatch": jax.config.read("jax_cpu_enable_async_dispatch"),
                  "malloc_conf": os.environ.get("MALLOC_CONF"), "note": host_memory.allocator_note(),
                  "kept_gib": kept, "released_gib": resident() - base}))
"""


def run_probe(**environ) -> dict:
    base = {key: value for key, value in os.environ.items()
            if key not in ("LD_PRELOAD", "MALLOC_CONF", host_memory.ALLOCATOR_VARIABLE, host_memory.RESTARTED_VARIABLE)}
    result = subprocess.run([sys.executable, "-c", PROBE, "--flag", "value"], cwd=ROOT, capture_output=True, text=True,
                            env={**base, "JAX_PLATFORMS": "cpu", **environ}, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_the_process_started_again_runs_on_jemalloc_with_synchronous_dispatch_where_installed():
    installed = host_memory.jemalloc_library() is not None
    probe = run_probe()
    assert probe["argv"] == ["--flag", "value"]  # the same command line
    assert probe["jemalloc"] is installed
    assert probe["async_dispatch"] is not installed
    if installed:
        assert probe["malloc_conf"] == host_memory.KEEP_FREED_PAGES
        assert probe["note"].startswith("host memory: jemalloc, keeping freed pages")
        # Freed pages stay for the next step until released (after compiling).
        assert probe["kept_gib"] > 1.2 and probe["released_gib"] < 0.1, probe
    else:
        assert host_memory.INSTALL_HINT in probe["note"]
    told = run_probe(SELECTIVE_JAX_ALLOCATOR="system")
    assert (told["jemalloc"], told["async_dispatch"], told["malloc_conf"]) == (False, True, None)
    assert told["note"] == "host memory: the C library's malloc (SELECTIVE_JAX_ALLOCATOR=system)"


def test_the_log_line_says_which_malloc_runs_and_why(monkeypatch):
    monkeypatch.delenv(host_memory.ALLOCATOR_VARIABLE, raising=False)
    monkeypatch.setenv("JAX_PLATFORMS", "cuda")
    assert host_memory.allocator_note() is None  # an accelerator's buffers are not the C heap's
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    note = host_memory.allocator_note()
    library = host_memory.jemalloc_library()
    if host_memory.running_on_jemalloc():  # the suite itself started with jemalloc preloaded
        assert note.startswith("host memory: jemalloc")
    elif library:  # this process (pytest's) was not started again
        assert note == f"host memory: the C library's malloc; {library} is installed but not loaded in this process"
    else:
        assert host_memory.INSTALL_HINT in note
