# 15x15 RFs of 12px (8 layers, 225 RFs). Outer rings keep 2x2 pixels (d = 6), so a
# binary world shows at most 16 distinct patterns there: 8 states per RF.
_target_: sensorimotor_jax.retina.layout_from_lists
grid: 15
rf_size: 12
decimation: [1, 2, 3, 4, 6, 6, 6, 6]
n_states: [60, 30, 20, 15, 10, 10, 8, 8]
