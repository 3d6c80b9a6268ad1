"""Shared test setup: a headless matplotlib, strict rank promotion, and explicit keys."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")  # before anything imports pyplot

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def seed() -> int:
    return 0


@pytest.fixture
def key(seed):
    """A fresh JAX PRNG key (new-style typed key)."""
    return jax.random.key(seed)


@pytest.fixture
def rng(seed) -> np.random.Generator:
    """A NumPy generator for test data (independent of the JAX keys under test)."""
    return np.random.default_rng(12345 + seed)
