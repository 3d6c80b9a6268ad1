"""Textured squares: "none" is today's environment bit for bit; stripes/checker match a NumPy painter."""

import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hydra.utils import instantiate
from hypothesis import given, settings
from hypothesis import strategies as st

from sensorimotor_jax.environment import squares_environment


def frozen_squares(key, *, size=256, n_squares=24, min_side=6, max_side=36):
    """Frozen copy of squares_environment before textures (commit 18a994d)."""
    k_side, k_pos = jax.random.split(key)
    side = jax.random.randint(k_side, (n_squares,), min_side, max_side + 1)
    corner = jax.random.randint(k_pos, (n_squares, 2), -max_side + 1, size)
    px = jnp.arange(size)
    rows = (px[None, :] >= corner[:, :1]) & (px[None, :] < corner[:, :1] + side[:, None])
    cols = (px[None, :] >= corner[:, 1:]) & (px[None, :] < corner[:, 1:] + side[:, None])
    covered = rows.astype(jnp.float32).T @ cols.astype(jnp.float32)
    return jnp.where(covered > 0, 255, 0).astype(jnp.uint8)


# sha256 of the pre-texture function's output (computed from commit 18a994d's environment.py).
FROZEN_DIGESTS = [
    (0, {}, "73f3e1d0053f3b59620b882acb8af1999728f51a80a4af5c7dc1208f0b2470c6"),
    (1, dict(size=128, n_squares=32, min_side=2, max_side=10),
     "37944a44c8b7be388d12c128a0cce14bcfcbbfe0aca90aa29246b082e467f7be"),
    (7, dict(size=64, n_squares=96, min_side=1, max_side=64),
     "f47a8ec3e9aff2318d896942282ad4fe37d6391c82914f54a5da8a37de1300c6"),
]

PARAMS = st.tuples(st.integers(0, 2**31 - 1), st.integers(8, 72), st.integers(0, 40), st.integers(1, 12),
                   st.integers(0, 20))


def _draws(key, size, n, min_side, max_side):
    """The squares' sides, corners and stripe orientations, as the docstring documents them."""
    k_side, k_pos = jax.random.split(key)
    side = np.asarray(jax.random.randint(k_side, (n,), min_side, max_side + 1))
    corner = np.asarray(jax.random.randint(k_pos, (n, 2), -max_side + 1, size))
    vertical = np.asarray(jax.random.bernoulli(jax.random.fold_in(key, 1), 0.5, (n,)))
    return side, corner, vertical


def painter(key, size, n, min_side, max_side, texture, period):
    """NumPy reference: paint the squares one after the other, each band pixel by pixel."""
    side, corner, vertical = _draws(key, size, n, min_side, max_side)
    img = np.zeros((size, size), np.uint8)
    for i in range(n):
        for r in range(max(corner[i, 0], 0), min(corner[i, 0] + side[i], size)):
            for c in range(max(corner[i, 1], 0), min(corner[i, 1] + side[i], size)):
                br, bc = (r - corner[i, 0]) // period % 2, (c - corner[i, 1]) // period % 2
                if texture == "stripes":
                    on = (bc if vertical[i] else br) == 0
                else:
                    on = (br + bc) % 2 == 0
                img[r, c] = 255 if on else 0
    return img


@pytest.mark.parametrize("seed,kw,digest", FROZEN_DIGESTS)
def test_none_matches_the_frozen_digests(seed, kw, digest):
    for texture_kw in ({}, {"texture": "none"}, {"texture": "none", "period": 3}):
        img = np.asarray(squares_environment(jax.random.key(seed), **kw, **texture_kw))
        assert hashlib.sha256(img.tobytes()).hexdigest() == digest


@settings(max_examples=15, deadline=None)
@given(PARAMS)
@pytest.mark.integration
def test_none_is_bit_identical_to_the_frozen_function(p):
    seed, size, n, lo, extra = p
    kw = dict(size=size, n_squares=n, min_side=lo, max_side=lo + extra)
    key = jax.random.key(seed)
    np.testing.assert_array_equal(np.asarray(squares_environment(key, texture="none", **kw)),
                                  np.asarray(frozen_squares(key, **kw)))


@settings(max_examples=12, deadline=None)
@given(PARAMS, st.sampled_from(["stripes", "checker"]), st.integers(1, 9))
@pytest.mark.integration
def test_textures_match_the_numpy_painter(p, texture, period):
    seed, size, n, lo, extra = p
    key = jax.random.key(seed)
    got = np.asarray(squares_environment(key, size=size, n_squares=n, min_side=lo, max_side=lo + extra,
                                         texture=texture, period=period))
    np.testing.assert_array_equal(got, painter(key, size, n, lo, lo + extra, texture, period))
    plain = np.asarray(squares_environment(key, size=size, n_squares=n, min_side=lo, max_side=lo + extra))
    assert not np.any(got & ~plain), "a texture must stay inside the plain squares"


@pytest.mark.parametrize("period", [1, 3, 4, 7])
def test_a_stripe_square_has_the_period(period):
    """One square well inside the image: each row (or column) is constant, the others alternate every period px."""
    orientations = set()
    for seed in range(12):
        key = jax.random.key(seed)
        plain = np.asarray(squares_environment(key, size=96, n_squares=1, min_side=30, max_side=30))
        img = np.asarray(squares_environment(key, size=96, n_squares=1, min_side=30, max_side=30,
                                             texture="stripes", period=period))
        r, c = np.nonzero(plain)
        if len(r) != 30 * 30:  # cut by the border
            continue
        sq = img[r.min():r.max() + 1, c.min():c.max() + 1] // 255
        vertical = bool(np.all(sq == sq[:1]))  # every row alike: vertical stripes
        profile = sq[0] if vertical else sq[:, 0]
        assert np.all(sq == (profile[None, :] if vertical else profile[:, None]))
        expect = (np.arange(30) // period) % 2 == 0  # white first, period px per band
        np.testing.assert_array_equal(profile.astype(bool), expect)
        assert not np.any(img[plain == 0])
        orientations.add(vertical)
    assert orientations == {True, False}, "both orientations should appear over 12 keys"


def test_a_period_covering_the_square_is_plain(key):
    kw = dict(size=64, n_squares=20, min_side=2, max_side=9)
    plain = np.asarray(squares_environment(key, **kw))
    for texture in ("stripes", "checker"):
        np.testing.assert_array_equal(np.asarray(squares_environment(key, texture=texture, period=9, **kw)), plain)


@pytest.mark.integration
def test_textures_vmap_like_make_environments(key):
    import functools

    from sensorimotor_jax.environment import make_environments

    make = functools.partial(squares_environment, size=48, n_squares=6, min_side=3, max_side=12, texture="stripes")
    envs = np.asarray(make_environments(key, make, 3))
    for i, k in enumerate(jax.random.split(key, 3)):
        np.testing.assert_array_equal(envs[i], np.asarray(make(k)))


@pytest.mark.parametrize("kw,name", [
    (dict(texture="dots"), "the environment's texture"),
    (dict(texture=None), "the environment's texture"),
    (dict(texture="Stripes"), "the environment's texture"),
    (dict(texture="stripes", period=0), "the environment's period"),
    (dict(texture="stripes", period=2.5), "the environment's period"),
    (dict(texture="checker", period=True), "the environment's period"),
    (dict(period=-1), "the environment's period"),
])
def test_bad_texture_arguments_are_refused(key, kw, name):
    with pytest.raises(ValueError, match=name):
        squares_environment(key, size=32, n_squares=3, min_side=2, max_side=5, **kw)


def test_the_textured_config_is_the_squares_family_with_stripes(compose_cfg, key):
    cfg = compose_cfg(["env=textured", "env.generator.size=64"])
    assert cfg.env.name == "squares" and cfg.env.generator.texture == "stripes"
    img = np.asarray(instantiate(cfg.env.generator)(key))
    plain = np.asarray(instantiate(compose_cfg(["env=squares", "env.generator.size=64"]).env.generator)(key))
    assert not np.any(img & ~plain) and 0 < img.sum() < plain.sum()
