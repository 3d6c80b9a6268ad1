# 11x11 RFs of 12px (6 layers).
_target_: sensorimotor_jax.retina.layout_from_lists
grid: 11
rf_size: 12
decimation: [1, 2, 3, 4, 6, 6]
n_states: [60, 30, 20, 15, 10, 10]
