"""The run's ``threads`` key: one CPU thread count for every library a run computes with.

Why: jobs of a sweep that run side by side (``hydra/launcher=joblib``, several SLURM tasks
on a node) would each start a pool per library sized to every core, and oversubscribe
the machine; an environment variable alone (OMP_NUM_THREADS) does not reach the pools
that are already started, nor livepose's own TSDF threads.
"""

from __future__ import annotations

import logging
import os
import warnings
from typing import Optional

__all__ = ["apply_threads"]

log = logging.getLogger("livepose.run")

_ENV_KEYS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


def apply_threads(n: Optional[int]) -> None:
    """Use ``n`` threads from now on: torch (intra-op), numba, livepose's TSDF engine, and the
    OpenMP / BLAS variables for anything started later. None leaves everything as it is.

    A method's own ``method.threads`` (torch, at build) still wins over this for that method.
    """
    if n is None:
        return
    n = int(n)
    for key in _ENV_KEYS:
        os.environ[key] = str(n)
    try:
        import numba

        with warnings.catch_warnings():  # starting numba's pool says which threading layers it skipped
            warnings.simplefilter("ignore", numba.NumbaWarning)
            numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    except (ImportError, ValueError):  # pragma: no cover - numba missing or its pool is smaller
        pass
    import torch

    torch.set_num_threads(n)  # after numba: starting numba's OpenMP layer resets the shared OpenMP count
    from livepose.core.tsdf import set_num_threads

    set_num_threads(n)
    log.info("threads=%d: torch, numba, the TSDF engine and OpenMP/BLAS use %d thread(s)", n, n)
