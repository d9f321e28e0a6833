"""Shared session fixtures: the tiny world and its dataset, built once and used by every test that
needs them, so that no test depends on what an earlier run left in the cache."""

from __future__ import annotations

import os
import warnings

import pytest

from mmn import dataset as D, world as W
from mmn.errors import MMNWarning

# The suite computes in fp32 on every machine ("auto" would pick bf16 on AMX CPUs); the precision
# tests ask for bf16 and for "auto" explicitly.
os.environ.setdefault("MMN_PRECISION", "fp32")

# Under pytest-xdist each worker's torch gets its share of the cores (the repository's conftest.py
# puts the share in the environment, for the processes the worker starts; torch may be loaded already).
if os.environ.get("OMP_NUM_THREADS") and os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    import torch

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


@pytest.fixture(scope="session")
def tiny_world():
    """The ``tiny`` world, seed 0, in ``mmn.utils.data_root()`` (generated if missing; the
    notebooks run by nbval in the same session read the same folder)."""
    return W.ensure_world("tiny", seed=0)


@pytest.fixture(scope="session")
def tiny_world_dataset(tiny_world):
    """The tiny world's 2D-3D patch dataset folder (mined if missing)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        return D.ensure_dataset(tiny_world).root
