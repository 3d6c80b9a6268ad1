# @package _global_
# White noise's structure recovered in full: 10 noise fields x 1e7 saccades = 1e8
# saccades of views that rarely repeat (an expected 0.12% of the saccades start where an
# earlier one of the same field did), about 11 minutes on 2 CPU cores:
#   python -m sensorimotor_jax +experiment=noise_full
# Detect the couplings by significance (structure_recovery_significance, the coupling
# graph): the cross-resolution pairs share 4 pixels, and their MI (about 1e-5 nats) is
# below the plug-in estimator's bias.
defaults:
  - override /env: noise_field
exploration:
  n_environments: 10
  n_saccades: 10000000
run:
  checkpoint_every: 100   # 5000 chunks of 2e4 saccades
