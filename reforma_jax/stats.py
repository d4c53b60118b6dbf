"""Statistics every results file shares: the spread across policy seeds is the sample std (ddof = 1)."""

from __future__ import annotations

from typing import Any

import numpy as np


def sample_std(values: Any) -> Any:
    """The sample standard deviation (ddof = 1) over the last axis of values [..., n]: a float for a vector, a list
    for [rows, n]. NaN where n < 2: one value estimates no spread (and numpy would warn)."""
    v = np.asarray(values, np.float64)
    s = np.std(v, axis=-1, ddof=1) if v.shape[-1] > 1 else np.full(v.shape[:-1], np.nan)
    return s.tolist()
