"""check_distinct_samples against np.unique on fresh samples with many repeated rows."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sensorimotor_jax.retina import RetinaLayout
from sensorimotor_jax.run_checks import check_distinct_samples

LAYOUT = RetinaLayout(3, 4, (1, 2), (5, 3))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12), levels=st.integers(1, 3))
def test_refuses_exactly_when_an_rf_has_fewer_distinct_rows_than_states(seed, n, levels):
    rng = np.random.default_rng(seed)
    samples = tuple(rng.integers(0, levels, (len(rfs), n, LAYOUT.layer_dim(layer))).astype(np.float32)
                    for layer, rfs in enumerate(LAYOUT.rfs_of_layer))
    short = [(layer, pos) for layer, x in enumerate(samples) for pos in range(len(x))
             if len(np.unique(x[pos], axis=0)) < LAYOUT.n_states[layer]]
    if short:
        layer, pos = short[0]
        rf = LAYOUT.paper_number(LAYOUT.rfs_of_layer[layer][pos])
        with pytest.raises(ValueError, match=rf"RF {rf} \(layer {layer}\) saw only"):
            check_distinct_samples(samples, LAYOUT)
    else:
        check_distinct_samples(samples, LAYOUT)



@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2049, 2600), where=st.sampled_from(["head", "tail", "none"]))
def test_past_the_first_samples_it_refuses_exactly_as_np_unique_counts(seed, n, where):
    # Two distinct rows (fewer than any RF's states) but for a few distinct ones among the
    # first samples, after them, or nowhere.
    rng = np.random.default_rng(seed)
    samples = []
    for layer, rfs in enumerate(LAYOUT.rfs_of_layer):
        x = np.zeros((len(rfs), n, LAYOUT.layer_dim(layer)), np.float32)
        x[:, :, 0] = rng.integers(0, 2, (len(rfs), n))
        if where != "none":
            sl = slice(n - 3, None) if where == "tail" else slice(None, 3)
            x[:, sl] = rng.normal(size=x[:, sl].shape)
        samples.append(x)
    n_distinct = [len(np.unique(x[pos], axis=0)) for layer, x in enumerate(samples) for pos in range(len(x))]
    n_states = [LAYOUT.n_states[layer] for layer, x in enumerate(samples) for _ in range(len(x))]
    if any(d < k for d, k in zip(n_distinct, n_states)):
        with pytest.raises(ValueError, match=r"saw only \d+ distinct"):
            check_distinct_samples(tuple(samples), LAYOUT)
    else:
        check_distinct_samples(tuple(samples), LAYOUT)
