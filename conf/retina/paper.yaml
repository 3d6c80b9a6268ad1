# The paper's retina: 7x7 RFs of 12x12 px, 4 layers (rings) around the fovea.
_target_: sensorimotor_jax.retina.layout_from_lists
grid: 7
rf_size: 12
decimation: [1, 2, 3, 6]   # keep one pixel in every k rows and columns, fovea first
n_states: [60, 30, 20, 10] # K-means states per RF, fovea first
