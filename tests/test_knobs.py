"""Every knob bounded: each integer of the config, at its largest legal value and one past it,
is refused up front (a ValueError before any heavy work) or fits the memory estimate; and the
estimate's terms for the knobs added by issue 19 bound what XLA allocates."""

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import DictConfig, ListConfig, OmegaConf

from sensorimotor_jax import config as run_config
from sensorimotor_jax import environment, pipeline, run_checks, search
from sensorimotor_jax.app import MAX_FIGURE_PROCESSES, _int, experiment_config, figure_processes, run_options, run_seed
from sensorimotor_jax.pipeline import (
    ExperimentConfig,
    RunOptions,
    check_config,
    check_run,
    estimate_memory,
    memory_budget,
)
from sensorimotor_jax.retina import RetinaLayout, saccade_set
from sensorimotor_jax.sensor import init_sensor, readout_tables
from sensorimotor_jax.worlds import ImageStack

TINY = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))

# Every environment and retina group, so that a knob of any group is walked.
CONFIGS = [["+experiment=tiny", f"env={env}"] for env in ("squares", "squares_small", "textured", "noise",
                                                           "noise_field")]
CONFIGS += [[f"retina={retina}"] for retina in ("paper", "r9", "r11", "r15")]
CONFIGS += [["retina=r21", "env.generator.size=640"]]  # 256 px cannot hold it


def _side(cfg) -> int:
    return int(cfg.env.generator.size)


def _margin_px(cfg) -> int:
    """The largest saccade in pixels (the room kept around the retina)."""
    layout = experiment_config(cfg).layout
    return int(np.abs(saccade_set(layout, cfg.saccades)).max()) * int(cfg.retina.rf_size)


def _positions(cfg) -> int:
    """Retina positions per environment that K-means samples from (exploration.position_range)."""
    size_px = int(cfg.retina.grid) * int(cfg.retina.rf_size)
    return (_side(cfg) - size_px - 2 * _margin_px(cfg) + 1) ** 2


def _layer_dim(cfg, layer: int) -> int:
    return (int(cfg.retina.rf_size) // int(cfg.retina.decimation[layer])) ** 2


def _largest_rf_size(cfg) -> int:
    """The largest rf_size (a multiple of every decimation) that fits the retina and its saccades
    into the environment: (grid + 2 m) rf_size <= size, m the largest saccade in RFs."""
    step = STEP["retina.rf_size"](cfg)
    m = _margin_px(cfg) // int(cfg.retina.rf_size)
    return _side(cfg) // (int(cfg.retina.grid) + 2 * m) // step * step


# The largest legal value of each knob with an explicit bound (given the rest of the config), as
# check_config, check_options, the app, the retina and the generators enforce it. List knobs
# ("[]") are varied at their first and last element.
HARD = {
    "seed": lambda cfg, i: 2**63 - 1,  # app.run_seed: what jax.random.key takes
    "exploration.n_saccades": lambda cfg, i: run_config.MAX_SACCADES_PER_ENVIRONMENT,
    "kmeans.max_iter": lambda cfg, i: run_config.MAX_KMEANS_ITER,
    "search.max_saccades": lambda cfg, i: (_side(cfg) - int(cfg.retina.grid) * int(cfg.retina.rf_size) + 1) ** 2,
    "run.devices": lambda cfg, i: jax.device_count(),
    "run.figure_processes": lambda cfg, i: MAX_FIGURE_PROCESSES,  # app._run_in
    "retina.grid": lambda cfg, i: 2 * len(cfg.retina.decimation) - 1,  # one layer per value of the lists
    "retina.rf_size": lambda cfg, i: _largest_rf_size(cfg),
    "retina.decimation[]": lambda cfg, i: int(cfg.retina.rf_size),
    "retina.n_states[]": lambda cfg, i: min(int(cfg.exploration.n_environments) * _positions(cfg),
                                            256 ** min(_layer_dim(cfg, i), 8)),  # distinct views an RF can see
    "env.generator.size": lambda cfg, i: environment.MAX_SIDE,
    "env.generator.n_squares": lambda cfg, i: environment.MAX_SIZE,
    "env.generator.min_side": lambda cfg, i: int(cfg.env.generator.max_side),
    "env.generator.max_side": lambda cfg, i: environment.MAX_SIZE,
    "env.generator.period": lambda cfg, i: environment.MAX_SIZE,
}
# "One past" a knob whose legal values are spaced: rf_size must be a multiple of every decimation.
STEP = {"retina.rf_size": lambda cfg: math.lcm(*(int(d) for d in cfg.retina.decimation))}
# No bound but the memory estimate: the largest legal value is the largest whose estimate fits.
MEMORY = {"exploration.n_environments": "n_environments",
          "kmeans.n_samples": "kmeans_samples", "exploration.n_fixations": "n_fixations",
          "search.n_trials": "search_trials"}
# Any value runs: a chunk past n_saccades is built at n_saccades (exploration.schedule).
CLAMPED = {"exploration.chunk_size"}
# Integer knobs that are intentionally not bounded, and why.
UNBOUNDED = {
    "run.checkpoint_every": "chunks between checkpoints: past the chunks it means at the end of each environment",
    "run.distributed.initialization_timeout": "seconds to wait for the other processes: time, not memory",
}


def _int_leaves(node, prefix=""):
    """(knob, index or None) of every integer in the config (list elements as ``key[]``)."""
    items = node.items() if isinstance(node, DictConfig) else enumerate(node)
    for k, v in items:
        built = not prefix and k in ("science", "options", "hydra")  # built from the other keys
        if isinstance(node, DictConfig) and (str(k).startswith("_") or built):
            continue
        key = f"{prefix}{k}" if isinstance(node, DictConfig) else prefix[:-1]
        if isinstance(v, DictConfig | ListConfig):
            yield from _int_leaves(v, f"{key}." if isinstance(v, DictConfig) else f"{key}.")
        elif isinstance(v, int) and not isinstance(v, bool):
            yield (f"{key}[]", k) if isinstance(node, ListConfig) else (key, None)


def _with(cfg, knob: str, index, value):
    cfg = cfg.copy()
    if knob.endswith("[]"):
        values = list(OmegaConf.select(cfg, knob[:-2]))
        values[index] = value
        OmegaConf.update(cfg, knob[:-2], values)
    else:
        OmegaConf.update(cfg, knob, value)
    return cfg


def _start(cfg) -> tuple[ExperimentConfig, RunOptions]:
    """What a run checks before any heavy work: the app's translation of the config
    (app.run_from_config's first lines) and pipeline.run's own checks."""
    config, options = experiment_config(cfg), run_options(cfg)
    run_seed(cfg)
    _int(cfg, "run.checkpoint_every", lo=-1)
    figure_processes(cfg)
    check_run(config, options)
    return config, options


def _outcome(cfg) -> str | tuple[ExperimentConfig, RunOptions]:
    """The config's :func:`_start`, or the refusal's message; refusals take no heavy work."""
    t0 = time.perf_counter()
    try:
        return _start(cfg)
    except ValueError as e:
        return str(e)
    finally:
        assert time.perf_counter() - t0 < 10, "the check did heavy work"


def _fits(started) -> bool:
    config, options = started
    shape = jax.eval_shape(config.environment, jax.random.key(0)).shape
    return sum(estimate_memory(config, tuple(shape), options).values()) <= memory_budget()


@pytest.fixture(scope="module")
def configs():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from sensorimotor_jax.app import CONFIG_DIR

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        out = [(overrides, compose(config_name="config", overrides=overrides)) for overrides in CONFIGS]
    GlobalHydra.instance().clear()
    return out


def test_the_walk_finds_every_knob_in_a_list(configs):
    found = {knob for _, cfg in configs for knob, _ in _int_leaves(cfg)}
    known = set(HARD) | set(MEMORY) | CLAMPED | set(UNBOUNDED)
    assert found - known == set(), f"integer knobs that no bound covers: {sorted(found - known)}"
    assert {"seed", "exploration.n_saccades", "retina.n_states[]", "env.generator.period"} <= found


def test_every_knob_one_past_its_largest_legal_value_is_refused_up_front(configs):
    for overrides, cfg in configs:
        assert not isinstance(_outcome(cfg), str), (overrides, _outcome(cfg))  # the config itself runs
        seen = set()
        for knob, index in _int_leaves(cfg):
            if knob not in HARD:
                continue
            for i in ({0, -1} if index is not None else {None}):
                if (knob, i) in seen:
                    continue
                seen.add((knob, i))
                hi = HARD[knob](cfg, i)
                step = STEP[knob](cfg) if knob in STEP else 1
                past = _outcome(_with(cfg, knob, i, hi + step))
                assert isinstance(past, str), (overrides, knob, i, hi + step)
                at = _outcome(_with(cfg, knob, i, hi))
                # The largest legal value is refused up front (by the memory estimate or a
                # constraint between knobs), or it passes and fits the estimate.
                assert isinstance(at, str) or _fits(at), (overrides, knob, i, hi)


def test_knobs_bounded_by_memory_alone_are_refused_past_the_estimate(configs):
    for overrides, cfg in configs[:2] + configs[5:6]:  # tiny squares, tiny 128 px squares, the paper's
        for knob, field in MEMORY.items():
            config, options = _start(cfg)
            shape = tuple(jax.eval_shape(config.environment, jax.random.key(0)).shape)

            def fits(v, config=config, field=field, options=options, shape=shape):
                return sum(estimate_memory(dataclasses.replace(config, **{field: v}), shape, options).values()) \
                    <= memory_budget()

            lo, hi = int(OmegaConf.select(cfg, knob)), 2**63
            assert fits(lo) and not fits(hi)
            while hi - lo > 1:  # the largest value whose estimate fits
                mid = (lo + hi) // 2
                lo, hi = (mid, hi) if fits(mid) else (lo, mid)
            assert not isinstance(_outcome(_with(cfg, knob, None, lo)), str), (overrides, knob, lo)
            past = _outcome(_with(cfg, knob, None, lo + 1))
            assert isinstance(past, str) and "GiB" in past, (overrides, knob, past)
            for huge in (2**63, 10**30):
                assert "GiB" in _outcome(_with(cfg, knob, None, huge)), (overrides, knob, huge)


def test_a_chunk_past_the_saccades_fits_the_estimate_of_the_saccades(configs):
    for overrides, cfg in configs[:2]:
        n = int(cfg.exploration.n_saccades)
        at_n = _outcome(_with(cfg, "exploration.chunk_size", None, n))
        for chunk in (n + 1, 2**63, 10**30):
            started = _outcome(_with(cfg, "exploration.chunk_size", None, chunk))
            assert not isinstance(started, str), (overrides, chunk, started)
            key = "ExperimentConfig.chunk_size"
            assert estimate_memory(started[0], (_side(cfg),) * 2, started[1])[key] == \
                estimate_memory(at_n[0], (_side(cfg),) * 2, at_n[1])[key]


# --------------------------------------------------------------------------- the new estimate terms


def test_the_search_estimate_bounds_what_xla_allocates_for_many_saccades():
    """search.max_saccades: the (n_trials, K) record is in the estimate (it was not: 1.5e6 saccades
    passed 4 GiB), and the estimate is at least XLA's figure for the search program."""
    layout, n, k = TINY, 200, 5000
    config = ExperimentConfig(layout=layout, search_trials=n, search_max_saccades=k, n_saccades=10_000,
                              chunk_size=2000, kmeans_samples=2000)
    need = estimate_memory(config, (128, 128))
    readout = readout_tables(init_sensor(jax.random.key(0), layout=layout), layout=layout)
    cents = tuple(jnp.zeros((len(r), layout.n_states[l], layout.layer_dim(l)), jnp.float32)
                  for l, r in enumerate(layout.rfs_of_layer))
    saccades = saccade_set(layout, "layer1")
    c = 8
    policy = search.SearchPolicy(jnp.zeros(c, jnp.int32), jnp.zeros(c, jnp.int32),
                                 jnp.zeros((c, max(layout.n_states), layout.n_states[0]), jnp.float32))
    m = search.run_search.lower(jax.random.key(0), jax.ShapeDtypeStruct((128, 128), jnp.uint8), readout, cents,
                                jnp.zeros((len(saccades), 2), jnp.int32), policy, layout=layout, n_trials=n, lo=6,
                                hi=92, max_saccades=k).compile().memory_analysis()
    xla = m.temp_size_in_bytes + m.output_size_in_bytes
    assert xla > 4 * n * k  # the record dominates at this K
    assert need["ExperimentConfig.search_trials"] + need["ExperimentConfig.search_max_saccades"] >= xla, (need, m)


def test_search_max_saccades_past_the_positions_is_refused():
    config = ExperimentConfig(layout=TINY, search_trials=20, n_saccades=2000, chunk_size=2000,
                              kmeans_samples=2000, environment=functools.partial(environment.squares_environment,
                                                                                 size=128, n_squares=32))
    n_positions = (128 - TINY.size_px + 1) ** 2
    check_config(dataclasses.replace(config, search_max_saccades=n_positions))
    for k in (n_positions + 1, 10**9):
        with pytest.raises(ValueError, match=r"ExperimentConfig\.search_max_saccades"):
            check_config(dataclasses.replace(config, search_max_saccades=k))


@pytest.mark.parametrize("texture", ["none", "stripes"])
def test_the_generator_estimate_bounds_what_xla_allocates(texture):
    """env.generator.n_squares: the squares generator's (n_squares, H, W) coverage of a textured
    environment is in the estimate (it was not: 200000 squares at 128 px passed 4 GiB)."""
    make_one = functools.partial(environment.squares_environment, size=128, n_squares=3000, texture=texture)
    config = ExperimentConfig(layout=TINY, environment=make_one, n_environments=3)
    need = estimate_memory(config, (128, 128))
    m = jax.jit(environment.make_environments, static_argnames=("make_one", "n")).lower(
        jax.random.key(0), make_one=make_one, n=3).compile().memory_analysis()
    xla = m.temp_size_in_bytes + m.output_size_in_bytes
    assert need["the environment's n_squares"] + need["ExperimentConfig.n_environments"] >= xla, (need, m)
    if texture != "none":
        assert xla > 3 * 3000 * 128 * 128 / 2  # the coverage dominates
    big = dataclasses.replace(config, environment=functools.partial(make_one, n_squares=200_000),
                              n_environments=10)
    got = estimate_memory(big, (128, 128))
    assert got["the environment's n_squares"] > (4 * 2**30 if texture != "none" else 0), (got, big.environment)


# --------------------------------------------------------------------------- too few distinct views


def test_more_states_than_the_views_an_rf_can_see_is_refused_by_check_config():
    """2 environments of 44 px allow 3 x 3 positions each: 18 views, fewer than 19 states."""
    env = functools.partial(environment.squares_environment, size=44, n_squares=3, min_side=2, max_side=6)
    layout = RetinaLayout(5, 6, (1, 2, 3), (19, 6, 4))
    config = ExperimentConfig(layout=layout, environment=env, n_environments=2, n_saccades=100, chunk_size=100,
                              kmeans_samples=2000, search_trials=10, n_fixations=10)
    with pytest.raises(ValueError, match=r"RetinaLayout\.n_states\[0\] = 19.*at most 18"):
        check_config(config)
    check_config(dataclasses.replace(config, layout=RetinaLayout(5, 6, (1, 2, 3), (18, 6, 4))))


def test_an_rf_that_sees_too_few_vectors_is_refused_before_kmeans_samples(monkeypatch):
    """Black environments of few positions: every RF sees one vector. The run is refused before
    the K-means samples are drawn (retina=r21 env.generator.size=300 took 83 s and 1.3 GiB)."""
    env = functools.partial(environment.squares_environment, size=44, n_squares=0)
    config = ExperimentConfig(layout=TINY, environment=env, n_environments=2, n_saccades=100, chunk_size=100,
                              kmeans_samples=2000, search_trials=10, n_fixations=10)

    def no_sampling(*a, **kw):
        raise AssertionError("K-means sampled before the check")

    monkeypatch.setattr(pipeline, "sample_views", no_sampling)
    with pytest.raises(ValueError, match=r"RF \d+ \(layer 0\) sees only 1 distinct sensory vectors at the 9 retina"):
        pipeline.run(config, jax.random.key(0), progress_bar=False)


def test_the_distinct_view_check_counts_like_numpy(rng):
    """_check_distinct_views against a set of every (environment, position) view of each RF."""
    readout = readout_tables(init_sensor(jax.random.key(1), layout=TINY), layout=TINY)
    envs = (rng.random((2, 40, 40)) < 0.02).astype(np.uint8) * 255
    lo, hi = 3, 7
    fewest = []
    for rows, cols in zip(readout.rows, readout.cols):
        rows, cols = np.asarray(rows), np.asarray(cols)
        fewest.append(min(len({envs[e, y + rows[i], x + cols[i]].tobytes() for e in range(2)
                               for y in range(lo, hi + 1) for x in range(lo, hi + 1)})
                          for i in range(len(rows))))
    stack, his = ImageStack(envs), np.array([[hi, hi]] * 2)
    run_checks._check_distinct_views(RetinaLayout(5, 6, (1, 2, 3), tuple(fewest)), stack, readout, lo, his)
    for layer in range(3):
        states = list(fewest)
        states[layer] += 1
        with pytest.raises(ValueError, match=rf"\(layer {layer}\) sees only {fewest[layer]} distinct"):
            run_checks._check_distinct_views(RetinaLayout(5, 6, (1, 2, 3), tuple(states)), stack, readout, lo, his)


@pytest.mark.integration
def test_the_app_refuses_too_few_views_before_it_starts_the_warmup(compose_cfg, tmp_path, monkeypatch):
    """The issue's repro, retina=r21 env.generator.size=300: the error came after the warm-up's
    K-means compile had started, and the process waited for it (83 s, 1.3 GiB)."""
    from sensorimotor_jax import app

    def no_warmup(*a, **kw):
        raise AssertionError("the warm-up started before the check")

    monkeypatch.setattr(app, "warmup", no_warmup)
    cfg = compose_cfg(["retina=r21", "env.generator.size=300", "run.compilation_cache=null",
                       "run.program_cache=null"])
    with pytest.raises(ValueError, match=r"RF \d+ \(layer 4\) sees only \d+ distinct sensory vectors"):
        app.run_from_config(cfg, tmp_path / "run")
