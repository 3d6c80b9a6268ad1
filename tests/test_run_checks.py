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
