# Defaults reproduce the paper (Laflaquiere): 7x7 retina, 8 saccades, 10 squares
# environments x 1e5 saccades, 2.5e4 K-means samples, 1000 search trials.
defaults:
  - retina: paper
  - env: squares
  - _self_

seed: 0
# layer1: the paper's 8 saccades (the fovea swaps with each RF of layer 1);
# all: the fovea swaps with every RF (Q = A - 1).
saccades: layer1

exploration:
  # The env's n_environments when it has one (null: every image of an image world, e.g.
  # env=folder), else 10.
  n_environments: ${oc.select:env.n_environments,10}
  n_saccades: 100000     # per environment
  chunk_size: 20000      # saccades per jitted chunk (one chunk of views in memory)
  n_fixations: 10000     # per environment: RF states counted against each other at the same instant

kmeans:
  n_samples: 25000
  max_iter: 100
  tol: 1.0e-4

search:
  n_trials: 1000
  max_saccades: 1        # saccades per trial, looking again after each (1: the paper's search)

# What the run computes, as the library's ExperimentConfig (built from the keys above;
# the checkpoint fingerprint is this node and the seed). Override the keys above, not these.
science:
  _target_: sensorimotor_jax.pipeline.ExperimentConfig
  layout: ${retina}
  environment: ${env.generator}
  saccades: ${saccades}
  n_environments: ${exploration.n_environments}
  n_saccades: ${exploration.n_saccades}
  chunk_size: ${exploration.chunk_size}
  kmeans_samples: ${kmeans.n_samples}
  kmeans_max_iter: ${kmeans.max_iter}
  kmeans_tol: ${kmeans.tol}
  search_trials: ${search.n_trials}
  search_max_saccades: ${search.max_saccades}
  n_fixations: ${exploration.n_fixations}

# How the run executes, as the library's RunOptions (built from the run keys below).
# Override the run keys, not these.
options:
  _target_: sensorimotor_jax.pipeline.RunOptions
  counts_backend: ${run.counts_backend}
  devices: ${run.devices}
  state_map: ${run.state_map}
  counts_memory_gb: ${run.counts_memory_gb}
  stage_peaks: ${run.stage_peaks}

# How the run executes; none of it changes a result, and a checkpoint resumes under any of it.
run:
  # The library's RunOptions (the options node above):
  counts_backend: auto   # auto | numba | onehot | scatter
  # Devices to split exploration and counting over: 1 = no sharding, 0 = all local
  # devices (all hosts' devices under jax.distributed).
  devices: 1
  # auto: look states up in a map of every retina position of each environment when that
  # needs fewer views than the saccades (same transitions); true / false: always / never.
  state_map: auto
  # GiB the counts table may take; a run whose (Q, S, S) table needs more streams it:
  # transitions spooled to the run dir, counted one slab of saccades at a time, the
  # counts written to counts.zarr (one chunk per saccade) instead of into model.npz.
  counts_memory_gb: 1.0
  # Record each stage's own peak memory (results.json stage_peak_rss_mib) by resetting the
  # process's high-water mark at each stage: /usr/bin/time and getrusage then miss the earlier peaks.
  stage_peaks: false
  # The app's:
  checkpoint_every: 10   # chunks between checkpoints (and at the end of each environment); -1: never
  progress_bar: null     # null: only on a terminal
  figures: true
  # Processes that draw the figures beside this one when the run ends (this one draws what
  # they have not taken). auto: the one that python -m sensorimotor_jax forks at start-up
  # (Linux, 2 or more cores), which imports matplotlib while the run starts; elsewhere 0.
  # 0: this process draws them all. N: N spawned processes (each re-imports JAX and Hydra).
  figure_processes: auto
  # Several processes, one run (one process per host or GPU, e.g. SLURM tasks): each calls
  # jax.distributed.initialize() first; with devices=0 the mesh then spans every process's
  # devices. Only process 0 writes files. The last three null: detected (SLURM, Open MPI, TPU).
  distributed:
    enabled: false
    coordinator_address: null  # host:port of process 0, e.g. 127.0.0.1:12345
    num_processes: null
    process_id: null           # 0 .. num_processes - 1
    initialization_timeout: 300  # seconds to wait for every process to join (1 .. 86400)
  # Compiled XLA programs are kept here, so that every run after the first skips
  # compilation. null: no cache.
  compilation_cache: ~/.cache/sensorimotor_jax/xla
  # Traced programs (jax.export) are kept here, so that later runs also skip tracing and
  # lowering. null: no cache.
  program_cache: ~/.cache/sensorimotor_jax/programs

hydra:
  job:
    name: run
    chdir: false
  run:
    dir: outputs/${env.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job_logging:
    # At INFO the log holds this project's lines; other libraries' only from WARNING on
    # (JAX logs its backend probing, e.g. "Unable to initialize backend 'tpu'", at INFO).
    root:
      level: WARNING
    loggers:
      sensorimotor_jax:
        level: INFO
      __main__:
        level: INFO
  callbacks:
    # Locks the run dir (one run at a time) and reports a multirun's failed jobs at its end.
    run_guard:
      _target_: sensorimotor_jax.app.RunGuard
