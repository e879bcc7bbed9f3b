"""Host memory of the CPU training step: an allocator that keeps the memory it frees.

XLA:CPU allocates a step's temporaries afresh for every execution, and glibc's ``malloc``
hands blocks that large back to the kernel when they are freed, so every step faults its
pages in again: on a 2-core Zen 5 VM a Selective-IGEV step at 320x736 took 2.9 million page
faults and 24-27 s of system time in its 47-53 s. jemalloc with its decay switched off keeps
freed pages for the next step: 31-35 s, no faults (README, "Speed and memory").

So ``train.py`` (:func:`run_training_on_jemalloc`) runs itself again on jemalloc when the step
runs on the CPU and ``libjemalloc.so.2`` is installed (Debian and Ubuntu: ``apt-get install
libjemalloc2``), and there dispatches JAX's work synchronously: dispatched asynchronously, the
next step's temporaries are allocated before the last step's are freed, and a heap that keeps
freed memory keeps both (Selective-RAFT: 21.7 against 12.4 GiB). ``SELECTIVE_JAX_ALLOCATOR=system``
keeps the C library's ``malloc``. GPUs and TPUs allocate their buffers elsewhere: nothing changes
where JAX has one.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib.metadata
import importlib.util
import os
import sys
from typing import Mapping

from selective_jax.errors import UserError

ALLOCATOR_VARIABLE = "SELECTIVE_JAX_ALLOCATOR"
ALLOCATORS = ("jemalloc", "system")
# Never hand freed pages back to the kernel (jemalloc's default returns them after 10 s,
# which a 30-60 s step outlasts: twice glibc's page faults).
KEEP_FREED_PAGES = "dirty_decay_ms:-1,muzzy_decay_ms:-1"
# Set in the environment of the process started again, so that a preload the dynamic
# loader ignored (it only warns) cannot start it once more.
RESTARTED_VARIABLE = "SELECTIVE_JAX_ON_JEMALLOC"
INSTALL_HINT = "apt-get install libjemalloc2"


def chosen_allocator(environ: Mapping[str, str]) -> str:
    choice = environ.get(ALLOCATOR_VARIABLE, "jemalloc")
    if choice not in ALLOCATORS:
        raise UserError(f"{ALLOCATOR_VARIABLE}={choice!r}: give one of {', '.join(ALLOCATORS)}, or leave it unset")
    return choice


def accelerator_expected(environ: Mapping[str, str]) -> bool:
    """Whether JAX will run on something other than the CPU, told without starting its
    backend (which ``jax.distributed.initialize`` must precede): ``JAX_PLATFORMS``'s first
    platform, else whether a GPU or TPU plugin is installed."""
    platforms = [name.strip() for name in environ.get("JAX_PLATFORMS", "").split(",") if name.strip()]
    if platforms:
        return platforms[0] != "cpu"
    plugins = importlib.metadata.entry_points(group="jax_plugins")
    return bool(plugins) or any(importlib.util.find_spec(name) is not None for name in ("jax_plugins", "libtpu"))


def jemalloc_library() -> str | None:
    """jemalloc's shared library as Linux's dynamic loader finds it (``libjemalloc.so.2``),
    or None (elsewhere ``LD_PRELOAD`` means nothing)."""
    return ctypes.util.find_library("jemalloc") if sys.platform.startswith("linux") else None


def running_on_jemalloc() -> bool:
    """Whether this process's ``malloc`` is jemalloc's (preloaded: its ``mallctl`` is global)."""
    return hasattr(ctypes.CDLL(None), "mallctl")


def jemalloc_environment(environ: Mapping[str, str], jemalloc: str | None, accelerator: bool) -> dict[str, str] | None:
    """The environment to run the training process again in, on jemalloc keeping freed
    pages; None where it runs on as it is: an accelerator, jemalloc not installed,
    ``SELECTIVE_JAX_ALLOCATOR=system``, or already started again. A ``MALLOC_CONF`` of the
    user's own stands; other preloads stay after jemalloc."""
    if chosen_allocator(environ) == "system" or accelerator or jemalloc is None or RESTARTED_VARIABLE in environ:
        return None
    preloads = " ".join(item for item in (jemalloc, environ.get("LD_PRELOAD", "")) if item)
    return {**environ, "LD_PRELOAD": preloads, "MALLOC_CONF": environ.get("MALLOC_CONF", KEEP_FREED_PAGES),
            RESTARTED_VARIABLE: "1"}


def run_training_on_jemalloc() -> None:
    """Start this program again on jemalloc where :func:`jemalloc_environment` says so
    (``os.execve``: the same interpreter, options and arguments); where it already runs on
    jemalloc and the CPU, dispatch synchronously. Call it first thing in a program's
    ``__main__``, before JAX starts its backend."""
    accelerator, on_jemalloc = accelerator_expected(os.environ), running_on_jemalloc()
    environ = jemalloc_environment(os.environ, jemalloc_library(), accelerator)
    if environ is not None and not on_jemalloc:
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], environ)
    if on_jemalloc and not accelerator:
        import jax

        jax.config.update("jax_cpu_enable_async_dispatch", False)


def allocator_note() -> str | None:
    """One line for a CPU training run's log: which ``malloc`` it runs on, and how to change
    it; None on an accelerator."""
    if accelerator_expected(os.environ):
        return None
    if running_on_jemalloc():
        return f"host memory: jemalloc, keeping freed pages ({ALLOCATOR_VARIABLE}=system for the C library's malloc)"
    if chosen_allocator(os.environ) == "system":
        return f"host memory: the C library's malloc ({ALLOCATOR_VARIABLE}=system)"
    library = jemalloc_library()
    if library:  # a program that did not call run_training_on_jemalloc, or a preload that failed
        return f"host memory: the C library's malloc; {library} is installed but not loaded in this process"
    return (f"host memory: the C library's malloc, which gives the step's memory back to the kernel after every "
            f"step; with jemalloc installed ({INSTALL_HINT}) train.py runs on it and the CPU step can be "
            f"a third faster")
