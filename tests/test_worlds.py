"""The environment seam: image worlds given as arrays, lists and folders, and what every stage asks of them."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from sensorimotor_jax import program_cache
from sensorimotor_jax.counts import counter
from sensorimotor_jax.environment import squares_environment
from sensorimotor_jax.exploration import _draws, explore, run_to_end, sample_sensory_vectors, sample_views
from sensorimotor_jax.images import load_images
from sensorimotor_jax.pipeline import ExperimentConfig, RunOptions, check_config, explored_environments, run
from sensorimotor_jax.retina import RetinaLayout, position_bounds, saccade_set
from sensorimotor_jax.sensor import init_sensor, readout_tables
from sensorimotor_jax.worlds import Environments, ImageStack, as_world, sample_indices

LAYOUT = RetinaLayout(grid=5, rf_size=6, decimation=(1, 2, 3), n_states=(8, 6, 4))  # a 30 px retina


def _squares(n: int, size: int = 64, seed: int = 0) -> np.ndarray:
    keys = jax.random.split(jax.random.key(seed), n)
    return np.stack([np.asarray(squares_environment(k, size=size, n_squares=size // 2, min_side=2, max_side=9))
                     for k in keys])


def _config(environment, **kw) -> ExperimentConfig:
    sizes = dict(n_saccades=1500, chunk_size=700, kmeans_samples=600, search_trials=40, n_fixations=300)
    return ExperimentConfig(layout=LAYOUT, environment=environment, **{**sizes, **kw})


def _arrays(result) -> dict:
    return {"counts": np.asarray(result.counts), "stay": result.grounding["stay_counts"],
            **{f"proto{i}": np.asarray(p) for i, p in enumerate(result.prototypes)},
            "reached": np.asarray(result.search.reached)}


def _assert_same(a, b):
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.integration
def test_an_array_world_is_the_generated_world_of_the_same_images():
    """A generator and the (E, H, W) array of its images give the same run (search aside: its image differs)."""
    make_one = functools.partial(squares_environment, size=64, n_squares=32, min_side=2, max_side=9)
    generated = run(_config(make_one, n_environments=3), jax.random.key(1), progress_bar=False)
    images = np.stack([generated.envs.image(e) for e in range(3)])
    given = run(_config(images), jax.random.key(1), progress_bar=False)
    assert given.config.n_environments == 3  # None: every image
    for k in ("counts", "stay", "proto0", "proto1", "proto2"):
        np.testing.assert_array_equal(_arrays(generated)[k], _arrays(given)[k], err_msg=k)


def test_float_images_in_0_1_give_the_states_of_the_uint8_images_they_scale_to():
    images = _squares(2)
    as_uint8 = run(_config(images), jax.random.key(2), progress_bar=False)
    as_float = run(_config(images.astype(np.float32) / 255), jax.random.key(2), progress_bar=False)
    as_list = run(_config([im.astype(np.float64) / 255 for im in images]), jax.random.key(2), progress_bar=False)
    _assert_same(_arrays(as_uint8), _arrays(as_float))
    _assert_same(_arrays(as_uint8), _arrays(as_list))


@pytest.mark.parametrize("bad, match", [
    (lambda ims: ims.astype(np.float32) * 2.0, r"\[0, 1\]"),
    (lambda ims: np.where(ims > 0, np.nan, 0.0), "NaN"),
    (lambda ims: np.repeat(ims[..., None], 3, axis=-1), "colour"),
    (lambda ims: ims.astype(np.int64), "int64"),
    (lambda ims: ims[0], r"one \(H, W\) image"),
    (lambda ims: [], "at least one image"),
    (lambda ims: "images", "got str"),
])
def test_bad_image_arrays_are_refused_with_what_was_wrong(bad, match):
    with pytest.raises(ValueError, match=match):
        ExperimentConfig(layout=LAYOUT, environment=bad(_squares(2)))


def test_an_image_too_small_for_the_retina_is_named_with_the_size_it_needs():
    images = [_squares(1)[0], np.zeros((40, 200), np.uint8)]  # 40 rows < 30 + 2 * 6
    with pytest.raises(ValueError, match=r"image 1 \(40x200 px\) is too small .* at least 42x42 px"):
        check_config(_config(images))


def test_images_of_different_sizes_run_and_positions_range_over_each_image():
    images = [_squares(1, 64)[0], np.asarray(_squares(1, 96, seed=3)[0][:50, :])]  # 64x64 and 50x96
    result = run(_config(images), jax.random.key(3), progress_bar=False)
    assert result.envs.shapes.tolist() == [[64, 64], [50, 96]]
    assert np.asarray(result.counts).sum() == 2 * 1500 * LAYOUT.n_rf ** 2
    margin = int(np.abs(np.asarray(saccade_set(LAYOUT, "layer1"))).max()) * LAYOUT.rf_size
    np.testing.assert_array_equal(position_bounds(result.envs.shapes, LAYOUT, margin),
                                  [[64 - 30 - margin] * 2, [50 - 30 - margin, 96 - 30 - margin]])


def test_the_draws_cover_each_axis_of_a_rectangular_range_and_stay_inside():
    pos, _ = _draws(jax.random.key(4), jnp.int32(0), 20_000, 3, (9, 40), 8)
    pos = np.asarray(pos)
    assert pos[:, 0].min() == 3 and pos[:, 0].max() == 9 and pos[:, 1].min() == 3 and pos[:, 1].max() == 40


def _explore_counts(envs, states: bool) -> np.ndarray:
    readout = readout_tables(init_sensor(jax.random.key(0), LAYOUT), LAYOUT)
    cents = tuple(jax.random.uniform(jax.random.fold_in(jax.random.key(5), layer),
                                     (len(rfs), LAYOUT.n_states[layer], LAYOUT.layer_dim(layer)), maxval=255.0)
                  for layer, rfs in enumerate(LAYOUT.rfs_of_layer))
    shifts = -np.asarray(saccade_set(LAYOUT, "layer1")) * LAYOUT.rf_size
    sink = counter(LAYOUT.rf_n_states, len(shifts), backend="scatter")
    p = run_to_end(explore(jax.random.key(6), envs, readout, cents, shifts, LAYOUT, sink, n_saccades=3000,
                           chunk_size=1000, margin=int(np.abs(shifts).max()), states=states))
    return np.asarray(sink.total(p.counts)), p.n_uniform


def test_state_maps_of_padded_images_count_as_sensing_every_view():
    """Images of different sizes share one padded shape on the device; the map and the sensed path agree."""
    images = [_squares(1, 64)[0], np.asarray(_squares(1, 90, seed=7)[0][:47, :]), np.zeros((44, 60), np.uint8)]
    envs = ImageStack(images)
    sensed, sensed_uniform = _explore_counts(envs, states=False)
    mapped, mapped_uniform = _explore_counts(envs, states=True)
    np.testing.assert_array_equal(sensed, mapped)
    assert sensed_uniform == mapped_uniform > 0  # the black image is uniform everywhere


def test_sample_views_draws_what_sample_sensory_vectors_draws():
    images = _squares(3)
    readout = readout_tables(init_sensor(jax.random.key(0), LAYOUT), LAYOUT)
    staged = jax.jit(sample_sensory_vectors, static_argnames=("n_samples", "lo", "hi"))  # as run() staged it
    want = staged(jax.random.key(8), jnp.asarray(images), readout, n_samples=900, lo=6, hi=25)
    got = sample_views(jax.random.key(8), ImageStack(images), readout, n_samples=900, lo=6,
                       hi=np.full((3, 2), 25))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


@pytest.mark.parametrize("stacked", [True, False])
def test_sample_views_gathers_the_pixels_that_numpy_indexing_reads(stacked, monkeypatch):
    # Both paths (stacked on the device; one image at a time on the host) against a plain NumPy read.
    from sensorimotor_jax import exploration

    if not stacked:
        monkeypatch.setattr(exploration, "_STACKED_BYTES", 0)
    images = _squares(3)
    readout = readout_tables(init_sensor(jax.random.key(1), LAYOUT), LAYOUT)
    his = np.array([[25, 20], [18, 25], [25, 25]])
    got = sample_views(jax.random.key(5), ImageStack(images), readout, n_samples=700, lo=6, hi=his)
    env_index, pos = (np.asarray(x) for x in exploration._view_draws(jax.random.key(5), 3, jnp.asarray(his), n=700,
                                                                      lo=6))
    assert (pos <= his[env_index]).all() and (pos >= 6).all()
    for g, r, c, a, b in zip(got, readout.rows, readout.cols, readout.alpha, readout.beta, strict=True):
        r, c, a, b = (np.asarray(v) for v in (r, c, a, b))
        e, pr, pc = env_index[None, :, None], pos[None, :, None, 0], pos[None, :, None, 1]
        pix = images[e, pr + r[:, None, :], pc + c[:, None, :]]
        want = a[:, None, :] * pix.astype(np.float32) + b[:, None, :]
        np.testing.assert_allclose(np.asarray(g), want, rtol=1e-6, atol=1e-4)


def test_a_smaller_n_environments_takes_a_seeded_sorted_sample_without_replacement():
    images = _squares(5)
    world = ImageStack(images)
    picked = world.environments(jax.random.key(9), 3)
    idx = sample_indices(jax.random.key(9), 5, 3)
    assert len(set(idx.tolist())) == 3 and list(idx) == sorted(idx)
    for i, e in enumerate(idx):
        np.testing.assert_array_equal(picked.image(i), images[e])
    assert world.environments(jax.random.key(9), None) is world
    with pytest.raises(ValueError, match="at most 5"):
        world.environments(jax.random.key(9), 6)
    with pytest.raises(ValueError, match="at most 5"):
        check_config(_config(images, n_environments=6))


def test_a_generator_that_takes_an_index_gets_each_environment_s_index():
    images = jnp.asarray(_squares(4))

    def nth(key, index):
        return images[index]

    envs = explored_environments(_config(nth, n_environments=4), jax.random.key(0))
    for e in range(4):
        np.testing.assert_array_equal(envs.image(e), np.asarray(images[e]))


def test_every_kind_of_environment_is_an_environments():
    from sensorimotor_jax.environment import NoiseField

    for world in (as_world(_squares(2)), NoiseField(64), as_world(functools.partial(squares_environment, size=64))):
        envs = world.environments(jax.random.key(0), 2)
        assert isinstance(envs, Environments) and envs.n == 2 and envs.image(0).dtype == np.uint8


def _write_folder(path, images):
    path.mkdir(exist_ok=True)
    for old in path.glob("*.png"):
        old.unlink()
    for i, im in enumerate(images):
        Image.fromarray(im).save(path / f"img{i}.png")


@pytest.mark.integration
def test_swapping_a_folder_s_files_under_the_same_caches_gives_the_new_folder_s_results(tmp_path):
    folder = tmp_path / "world"
    a, b = _squares(2, seed=10), _squares(2, seed=11)
    fresh_b = _arrays(run(_config(b), jax.random.key(0), progress_bar=False))
    program_cache.enable(tmp_path / "programs")
    try:
        _write_folder(folder, a)
        run(_config(load_images(folder)), jax.random.key(0), progress_bar=False)
        _write_folder(folder, b)
        again = run(_config(load_images(folder)), jax.random.key(0), progress_bar=False)
        b_one_pixel = b.copy()
        b_one_pixel[1, 40, 40] ^= 0xFF
        _write_folder(folder, b_one_pixel)
        changed = run(_config(load_images(folder)), jax.random.key(0), progress_bar=False)
    finally:
        program_cache.enable(None)
    _assert_same(_arrays(again), fresh_b)
    fresh_changed = _arrays(run(_config(b_one_pixel), jax.random.key(0), progress_bar=False))
    _assert_same(_arrays(changed), fresh_changed)


def test_the_digest_of_the_explored_environments_follows_their_pixels(tmp_path):
    folder = tmp_path / "world"
    images = _squares(2)
    _write_folder(folder, images)
    before = explored_environments(_config(load_images(folder)), jax.random.key(0)).digest()
    images[0, 5, 5] ^= 1
    _write_folder(folder, images)
    after = explored_environments(_config(load_images(folder)), jax.random.key(0)).digest()
    assert before != after
    in_memory = [explored_environments(_config(im), jax.random.key(0)).digest() for im in (images, images.copy())]
    assert in_memory[0] == in_memory[1] != explored_environments(_config(images[::-1].copy()),
                                                                 jax.random.key(0)).digest()


def test_a_folder_world_streams_its_images_and_matches_the_same_images_in_memory(tmp_path):
    folder = tmp_path / "world"
    images = _squares(3)
    _write_folder(folder, images)
    from_files = run(_config(load_images(folder)), jax.random.key(4), progress_bar=False,
                     options=RunOptions(state_map=False))
    in_memory = run(_config(images), jax.random.key(4), progress_bar=False, options=RunOptions(state_map=False))
    _assert_same(_arrays(from_files), _arrays(in_memory))
    assert from_files.envs.names == ("img0.png", "img1.png", "img2.png")


def test_a_folder_s_memory_estimate_does_not_grow_with_its_images(tmp_path):
    """Images held in memory are charged each; a folder's are read one at a time, charged once."""
    from sensorimotor_jax.pipeline import estimate_memory

    need = {}
    for n in (2, 6):
        images = _squares(n)
        _write_folder(tmp_path / f"f{n}", images)
        need[n] = (estimate_memory(_config(load_images(tmp_path / f"f{n}")))["ExperimentConfig.n_environments"],
                   estimate_memory(_config(images))["ExperimentConfig.n_environments"])
    assert need[2][0] == need[6][0] == 4 * 64 * 64
    assert (need[2][1], need[6][1]) == (2 * 2 * 64 * 64, 2 * 6 * 64 * 64)


def test_equal_generator_partials_share_their_programs_and_outside_ones_do_not(tmp_path, monkeypatch):
    """Two equal partials of a package generator are one static argument (no second trace),
    a changed argument is another; a generator from outside the package, which may read a
    file when traced, is never taken for an equal one (its file may have changed)."""
    import functools

    from sensorimotor_jax import environment
    from sensorimotor_jax.worlds import Generated, _make_environments

    def generated(**kw):
        return Generated(functools.partial(environment.squares_environment, size=48, n_squares=4, **kw))

    a, b, c = generated(), generated(), generated(max_side=9)
    assert a.make_one == b.make_one and hash(a.make_one) == hash(b.make_one) and a.make_one != c.make_one
    key = jax.random.key(0)
    a.environments(key, 2)
    size = _make_environments._cache_size()
    np.testing.assert_array_equal(b.environments(key, 2).image(1), a.environments(key, 2).image(1))
    assert _make_environments._cache_size() == size  # b reused a's program
    c.environments(key, 2)
    assert _make_environments._cache_size() == size + 1

    (tmp_path / "outside_world.py").write_text("def make(key, *, size):\n    import jax.numpy as jnp\n"
                                                 "    return jnp.zeros((size, size), jnp.uint8)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import outside_world

    d, e = (Generated(functools.partial(outside_world.make, size=40)) for _ in range(2))
    assert d.make_one != e.make_one


def test_a_generated_world_paints_a_runs_images_once_while_they_are_alive(monkeypatch):
    from sensorimotor_jax import worlds

    painted = []
    make = worlds._make_environments
    monkeypatch.setattr(worlds, "_make_environments", lambda *a, **kw: painted.append(kw["n"]) or make(*a, **kw))
    world = as_world(functools.partial(squares_environment, size=48))
    key = jax.random.key(3)
    first = explored_environments(_config(world, n_environments=2), key)  # as the app fingerprints them
    again = as_world(functools.partial(squares_environment, size=48)).environments(
        jax.random.split(key, 10)[1], 2)  # an equal world, the same key (as set_up draws it)
    assert again is first and painted == [2]
    want = np.stack([np.asarray(squares_environment(k, size=48)) for k in jax.random.split(jax.random.split(key, 10)[1],
                                                                                            2)])
    np.testing.assert_array_equal(np.stack([again.image(e) for e in range(2)]), want)
    other = world.environments(jax.random.key(4), 2)  # another key, another n: painted
    assert world.environments(jax.random.key(4), 3).n == 3 and painted == [2, 2, 3]
    assert other.digest() != first.digest()
    del first, again, other
    world.environments(jax.random.key(3), 2)  # none alive: painted again
    assert painted[-1] == 2 and len(painted) == 4
    outside = as_world(lambda k: squares_environment(k, size=48))  # may read a file that changed: never reused
    kept = outside.environments(jax.random.key(3), 2)
    assert outside.environments(jax.random.key(3), 2) is not kept
