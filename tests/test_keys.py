"""The run's PRNG keys: split once, and never a key derived again from one already split.

With JAX's (partitionable) threefry, ``fold_in(key, i)`` is ``split(key, n)[i]``: a key folded
from the run's root after it was split is one of the stage keys. The sequential search once
drew its "fresh" search environments from ``fold_in(key, 1)``, the key of the training
environments, and so searched in the environments it was trained on.
"""

import importlib.util
from pathlib import Path

import jax
import numpy as np
import pytest

from sensorimotor_jax import pipeline

ROOT = Path(__file__).resolve().parent.parent


def _data(keys) -> list[bytes]:
    return [np.asarray(jax.random.key_data(k)).tobytes() for k in keys]


def _sequential_search():
    spec = importlib.util.spec_from_file_location("sequential_search", ROOT / "experiments" / "sequential_search.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stage_keys_are_the_old_seven_then_new_ones():
    key = jax.random.key(3)
    keys = pipeline.stage_keys(key)
    assert _data(keys[:7]) == _data(jax.random.split(key, 7))  # the stages' draws did not move
    assert len(set(_data(keys))) == len(keys)


@pytest.mark.parametrize("seed", [0, 1, 12345])
@pytest.mark.parametrize("n_extra", [1, 4])
def test_sequential_search_keys_are_fresh(seed, n_extra):
    """Every key the sequential search draws with is new: none is a stage key, a key the
    stages derive (the training environments', the fixations' and the exploration's per
    environment), or another of its own."""
    module = _sequential_search()
    key = jax.random.key(seed)
    keys = pipeline.stage_keys(key)
    env_keys, search_keys = module.trial_keys(keys, n_extra)
    assert len(env_keys) == len(search_keys) == n_extra + 1
    assert _data(env_keys[:1]) == _data([keys.search_env]) and _data(search_keys[:1]) == _data([keys.search])
    used = set(_data(keys))
    for k in (keys.envs, keys.fixations, keys.explore, keys.samples):
        used |= set(_data(jax.random.split(k, 16)))
    drawn = _data(env_keys[1:] + search_keys[1:])
    assert len(set(drawn)) == len(drawn)
    assert not used & set(drawn)


def test_sequential_search_extra_environments_are_not_the_training_ones():
    """The search images from the extra keys differ from every training environment."""
    from sensorimotor_jax.worlds import as_world

    module = _sequential_search()
    config = pipeline.ExperimentConfig(n_environments=4)
    key = jax.random.key(0)
    keys = pipeline.stage_keys(key)
    world = as_world(config.environment)
    train = pipeline.explored_images(config, key)
    env_keys, _ = module.trial_keys(keys, 3)
    for k in env_keys:
        image = np.asarray(world.search_image(k))
        assert not any(np.array_equal(image, t) for t in train)


def test_host_seed_is_jax_random_bits_of_the_key():
    """The host-side threefry gives the seed JAX's own bits do, for typed and raw keys, and keys
    JAX cannot hash on the host (another implementation) still go through jax.random.bits."""
    import jax.numpy as jnp

    rng = np.random.default_rng(7)
    typed = list(jax.random.split(jax.random.key(int(rng.integers(2**31))), 40))
    raw = [jax.random.PRNGKey(int(s)) for s in rng.integers(0, 2**31, 10)]
    raw += [jnp.asarray(rng.integers(0, 2**32, 2, dtype=np.uint64).astype(np.uint32)) for _ in range(10)]
    for key in typed + raw:
        assert pipeline.host_seed(key) == int(jax.random.bits(key, dtype=jnp.uint32))
    assert pipeline._threefry_key_data(jax.random.key(3, impl="rbg")) is None
    rbg = jax.random.key(3, impl="rbg")
    assert pipeline.host_seed(rbg) == int(jax.random.bits(rbg, dtype=jnp.uint32))
