"""The persistent XLA compilation cache: a program compiled once (same shapes, same jax) loads from disk in later
processes instead of compiling again. On by default in `reproduce` (`--no-cache` turns it off)."""

from __future__ import annotations

import os
from pathlib import Path

import jax


def default_dir() -> Path:
    """$REFORMA_JAX_XLA_CACHE, else the user's cache folder (XDG_CACHE_HOME or ~/.cache)/reforma_jax/xla."""
    if os.environ.get("REFORMA_JAX_XLA_CACHE"):
        return Path(os.environ["REFORMA_JAX_XLA_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "reforma_jax" / "xla"


def enable(path: str | Path | None = None, min_compile_s: float = 1.0) -> Path:
    """Turn the cache on for this process (programs that took at least `min_compile_s` to compile are kept),
    unless one is already configured (a caller's or the test suite's own)."""
    if jax.config.jax_compilation_cache_dir:
        return Path(jax.config.jax_compilation_cache_dir)
    path = Path(path) if path is not None else default_dir()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)
    return path
