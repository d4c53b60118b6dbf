"""reforma_jax: REFORMA (robust RL for quadrotors with an adaptive adversary herd) on MuJoCo MJX."""

import contextlib
import io
import sys


def _import_mjx_quietly() -> None:
    """mujoco-mjx ≥ 4.2 prints "Failed to import warp: …" (and the same for mujoco_warp) on import when the optional
    warp package is absent; we never use warp. Drop those lines and pass everything else through."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx  # noqa: F401
    for line in buf.getvalue().splitlines(keepends=True):
        if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
            sys.stdout.write(line)


_import_mjx_quietly()  # first, before any module (ours or brax) imports mujoco.mjx

__version__ = "0.1.0"
