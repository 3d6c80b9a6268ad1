# 9x9 RFs of 12px (5 layers). Deeper rings get coarser sampling and fewer states.
_target_: sensorimotor_jax.retina.layout_from_lists
grid: 9
rf_size: 12
decimation: [1, 2, 3, 4, 6]
n_states: [60, 30, 20, 15, 10]
