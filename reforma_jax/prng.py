"""Named PRNG streams: every random stream of a run is `stream(key, "name")`, a `jax.random.fold_in` with a fixed
hash of the name, so streams never collide by an arithmetic accident (seed + offset) and read as what they are."""

from __future__ import annotations

import zlib

import jax


def tag(name: str) -> int:
    """The 31-bit integer a stream's name folds in (CRC-32: stable across runs, platforms and Python versions)."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def stream(key: jax.Array, name: str) -> jax.Array:
    """The key of the stream `name` under `key`."""
    return jax.random.fold_in(key, tag(name))
