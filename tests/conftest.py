"""Test session setup: a persistent XLA compilation cache, so programs that several tests build identically (the
same tiny trainer in a run and its resume, say) compile once per session. Compilation dominates this CPU suite."""

import os
import tempfile

# Compile fast, run slower: the suite is dominated by XLA:CPU compiling tiny programs, and LLVM's optimization
# passes are most of that (a herd test: 70 s → 47 s cold). XLA:CPU's older loop emitters, and its LLVM module in one
# piece, compile these programs faster still (the reproduce test's tiny plan: 249 s → 164 s on 2 cores, BENCHMARKS
# "Test suite"). Set before JAX initializes its backend; subprocesses (the notebook kernels, the sharded worker, the
# CLI) inherit it.
SUITE_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true",
                   "--xla_cpu_use_fusion_emitters=false", "--xla_cpu_parallel_codegen_split_count=1")
os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *SUITE_XLA_FLAGS]).strip()

# The suite starts cold, where keeping the traced programs (reforma_jax/xla_cache.py) costs each program its export
# (the tiny plan of test_reproduce: 463 s with them against 365 s in the run before, on 2 cores); the tests of that
# feature turn it on for themselves. Subprocesses inherit this.
os.environ.setdefault("REFORMA_JAX_KEEP_TRACED", "0")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("REFORMA_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "reforma_jax_test_xla")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# The slowest files first, measured on 2 cores (pytest --durations): the workers take files in collection order, so
# the long ones start at once and the short ones fill in behind them.
SLOWEST_FIRST = ("test_reproduce.py", "test_train.py", "test_rma.py", "test_herd.py", "test_multiprocess.py",
                 "test_cli.py", "test_sim.py", "test_archive.py", "test_notebooks.py", "test_envs.py", "test_tasks.py",
                 "test_evaluate.py", "test_methods.py", "test_rigid.py", "test_vocabulary.py", "test_sim_version.py",
                 "test_packaging.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the order within a file stays
