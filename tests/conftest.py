"""Test session setup: a persistent XLA compilation cache, so programs that several tests build identically (the
same tiny trainer in a run and its resume, say) compile once per session. Compilation dominates this CPU suite."""

import os
import tempfile

import jax

jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("REFORMA_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "reforma_jax_test_xla")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
