"""Suite-wide settings.

XLA's persistent compilation cache, in a fresh folder per run: many tests compile the same
tiny programs (the same model's forward in the evaluation and the prediction command, a
killed run and its resumption in two processes), and on a 2-core CPU compiling dominates.
The environment variables reach the tests' subprocesses too. Numerics are unchanged: a
cache hit is the same compiled program.
"""

import os
import tempfile

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="selective-jax-xla-cache-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
