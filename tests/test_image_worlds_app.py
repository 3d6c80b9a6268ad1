"""env=folder, env=natural and env=textures in the Hydra app: the factories, the yaml files, the CLI end to end."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import yaml
from PIL import Image

from sensorimotor_jax import images
from sensorimotor_jax.app import CONFIG_DIR, experiment_config
from sensorimotor_jax.image_worlds import image_folder, skimage_world

IMAGE_WORLDS = ("folder", "natural", "textures")
# The tiny retina (5 RFs of 6 px) and few saccades, samples and trials: seconds once compiled.
SMALL = ["+experiment=tiny", "exploration.n_saccades=2000", "exploration.chunk_size=1000",
         "exploration.n_fixations=500", "kmeans.n_samples=500", "search.n_trials=20"]
TINY_RETINA = ["retina.grid=5", "retina.rf_size=6", "retina.decimation=[1,2,3]", "retina.n_states=[8,6,4]"]
TINY_NEED = 5 * 6 + 2 * 6  # tiny retina: 5x5 RFs of 6 px, plus a one-RF saccade each way
METRICS = ("structure_recovery", "search_success_rate", "feature_match_accuracy", "map_disparity_continuity",
           "coupled_mi_mean", "uncoupled_mi_mean", "uniform_view_fraction", "search_success_rate_nontrivial")


def _cli(*args, cwd, timeout=600):
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "sensorimotor_jax", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _blocks(rng, h, w, side=4):
    """(h, w) in {0, 1}: random blocks of ``side`` px (views the tiny retina can tell apart)."""
    return np.kron(rng.integers(0, 2, (h // side + 1, w // side + 1)), np.ones((side, side)))[:h, :w]


def _mixed_folder(path: Path, rng) -> list[str]:
    """A folder of a gray 8-bit square, an RGB non-square and a 16-bit non-square PNG; their names, sorted."""
    path.mkdir()
    Image.fromarray((_blocks(rng, 60, 60) * 255).astype(np.uint8), "L").save(path / "a_gray.png")
    rgb = np.stack([_blocks(rng, 64, 70) * v for v in (255, 200, 100)], axis=-1).astype(np.uint8)
    Image.fromarray(rgb, "RGB").save(path / "b_rgb.png")
    Image.fromarray((_blocks(rng, 72, 50) * 65535).astype(np.uint16)).save(path / "c_16bit.png")
    assert [Image.open(p).mode for p in sorted(path.iterdir())] == ["L", "RGB", "I;16"]
    return ["a_gray.png", "b_rgb.png", "c_16bit.png"]


def _error_line(proc) -> str:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert lines[-1].startswith("error: "), proc.stderr[-3000:]
    return lines[-1]


# ------------------------------------------------------------------------------------------ configs

def test_every_env_file_is_a_generator_or_an_image_world():
    for path in (Path(CONFIG_DIR) / "env").glob("*.yaml"):
        node = yaml.safe_load(path.read_text())
        generator = node.get("generator", {})
        target = generator.get("_target_", "")
        image_world = target.startswith("sensorimotor_jax.image_worlds.")
        assert image_world == (path.stem in IMAGE_WORLDS), path.name
        if image_world:
            assert "n_environments" in node and node["n_environments"] is None, path.name  # every image


def test_natural_and_textures_name_the_library_lists():
    for name, expected in (("natural", images.NATURAL_IMAGES), ("textures", images.TEXTURE_IMAGES)):
        node = yaml.safe_load((Path(CONFIG_DIR) / "env" / f"{name}.yaml").read_text())
        assert tuple(node["generator"]["names"]) == expected
        assert node["name"] == name


@pytest.mark.parametrize("env", ["squares", "squares_small", "textured", "noise", "noise_field"])
def test_generator_worlds_still_explore_10(compose_cfg, env):
    cfg = compose_cfg([f"env={env}"])
    assert cfg.exploration.n_environments == 10
    assert experiment_config(cfg).n_environments == 10


def test_image_worlds_default_to_every_image(compose_cfg, tmp_path, rng):
    files = _mixed_folder(tmp_path / "imgs", rng)
    for overrides, n in ((["env=folder", f"env.path={tmp_path / 'imgs'}"], len(files)),
                         (["env=natural"], len(images.NATURAL_IMAGES)),
                         (["env=textures"], len(images.TEXTURE_IMAGES))):
        cfg = compose_cfg([*overrides, *TINY_RETINA])
        assert cfg.exploration.n_environments is None
        config = experiment_config(cfg)
        assert config.n_environments == n and config.environment.n == n
        assert config.environment.name == cfg.env.name
    cfg = compose_cfg(["env=folder", f"env.path={tmp_path / 'imgs'}", "exploration.n_environments=2", *TINY_RETINA])
    assert experiment_config(cfg).n_environments == 2


def test_folder_missing_path_is_a_clear_error(compose_cfg):
    with pytest.raises(ValueError, match=r"env=folder needs env\.path=DIR"):
        experiment_config(compose_cfg(["env=folder"]))


def test_unknown_generator_key_of_an_image_world_is_refused(compose_cfg, tmp_path, rng):
    _mixed_folder(tmp_path / "imgs", rng)
    cfg = compose_cfg(["env=folder", f"env.path={tmp_path / 'imgs'}", "+env.generator.size=64", *TINY_RETINA])
    with pytest.raises(ValueError, match=r"env\.generator\.size: .*takes no 'size'; its keys are path, "
                                         r"search_path, name"):
        experiment_config(cfg)
    with pytest.raises(ValueError, match=r"takes no 'size'; its keys are names, name"):
        experiment_config(compose_cfg(["env=natural", "+env.generator.size=64"]))


# ------------------------------------------------------------------------------------------ factories

def test_image_folder_reads_the_folder_and_its_search_folder(tmp_path, rng, key):
    files = _mixed_folder(tmp_path / "imgs", rng)
    (tmp_path / "search").mkdir()
    target = (rng.integers(0, 2, (50, 66)) * 255).astype(np.uint8)
    Image.fromarray(target, "L").save(tmp_path / "search" / "only.png")
    world = image_folder(tmp_path / "imgs", tmp_path / "search", name="mine")
    assert (world.name, world.n, world.names) == ("mine", 3, tuple(files))
    gray = np.asarray(Image.open(tmp_path / "imgs" / "a_gray.png"))
    np.testing.assert_array_equal(world.image(0), gray)
    np.testing.assert_array_equal(world.search_image(key), target)  # the search folder's, not an explored one
    assert image_folder(tmp_path / "imgs").search_image(key).shape in {(60, 60), (64, 70), (72, 50)}
    with pytest.raises(ValueError, match=r"search_path\).*does not exist"):
        image_folder(tmp_path / "imgs", tmp_path / "nope")
    with pytest.raises(ValueError, match="does not exist"):
        image_folder(tmp_path / "nope")


def test_skimage_world_keeps_the_names_through_a_sample(key):
    import skimage.data

    names = ["camera", "coins", "moon"]
    world = skimage_world(names, "few")
    assert world.names == tuple(names) and world.name == "few"
    sample = world.environments(key, 2)
    assert sample.n == 2 and len(set(sample.names)) == 2 and set(sample.names) <= set(names)
    for e, name in enumerate(sample.names):
        reference = np.asarray(getattr(skimage.data, name)())  # these three ship as 8-bit gray
        assert reference.dtype == np.uint8 and reference.ndim == 2
        np.testing.assert_array_equal(sample.image(e), reference)
    assert sample.digest() != world.environments(jax.random.key(1), 3).digest()


# ------------------------------------------------------------------------------------------ the CLI

@pytest.mark.integration
def test_folder_of_mixed_pngs_runs_end_to_end(tmp_path, rng):
    files = _mixed_folder(tmp_path / "imgs", rng)
    out = tmp_path / "run"
    proc = _cli("env=folder", f"env.path={tmp_path / 'imgs'}", *SMALL, "exploration.n_environments=null",
                f"hydra.run.dir={out}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    for k in METRICS:
        assert np.isfinite(res["metrics"][k]), k
    assert res["env"] == "folder"
    assert res["world"] == {"name": "folder", "path": str((tmp_path / "imgs").resolve()), "search_path": None,
                            "n_images": 3, "images": files}
    assert res["config"]["exploration"]["n_environments"] is None
    assert (out / "fig3.png").is_file()
    log_text = (out / "run.log").read_text()
    assert "RGB -> gray" in log_text and "16-bit -> scaled to 8 bits" in log_text


@pytest.mark.integration
def test_folder_sample_of_two_of_three(tmp_path, rng):
    files = _mixed_folder(tmp_path / "imgs", rng)
    out = tmp_path / "run"
    proc = _cli("env=folder", f"env.path={tmp_path / 'imgs'}", *SMALL, "exploration.n_environments=2",
                "run.figures=false", f"hydra.run.dir={out}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    world = json.loads((out / "results.json").read_text())["world"]
    assert world["n_images"] == 3
    assert len(world["images"]) == 2 and len(set(world["images"])) == 2 and set(world["images"]) <= set(files)
    assert world["images"] == sorted(world["images"])  # in the folder's order


@pytest.mark.integration
def test_natural_runs(tmp_path):
    out = tmp_path / "run"
    proc = _cli("env=natural", *SMALL, "run.figures=false", f"hydra.run.dir={out}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    assert res["world"]["name"] == "natural" and res["world"]["n_images"] == len(images.NATURAL_IMAGES)
    assert len(res["world"]["images"]) == 2 and set(res["world"]["images"]) <= set(images.NATURAL_IMAGES)  # tiny: 2
    for k in METRICS:
        assert np.isfinite(res["metrics"][k]), k


def test_natural_without_scikit_image_is_one_error_line_naming_the_extra(tmp_path):
    """A stand-in scikit-image that cannot be imported: the run stops with the extra to install, no traceback."""
    fake = tmp_path / "no_skimage" / "skimage"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text('raise ImportError("No module named skimage (a test stand-in)")\n')
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=os.pathsep.join(
        [str(fake.parent), *filter(None, [os.environ.get("PYTHONPATH")])]))
    proc = subprocess.run([sys.executable, "-m", "sensorimotor_jax", "env=natural", *SMALL,
                           f"hydra.run.dir={tmp_path / 'run'}"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert lines == ['error: env=natural needs scikit-image: pip install -e ".[images]"'], proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr


def _bad_folder(tmp_path, rng):
    path = tmp_path / "imgs"
    _mixed_folder(path, rng)
    Image.fromarray((rng.integers(0, 2, (TINY_NEED - 1, 80)) * 255).astype(np.uint8), "L").save(path / "d_small.png")
    return path


@pytest.mark.parametrize("overrides, message", [
    (["env.path={small}"],
     rf"d_small\.png \({TINY_NEED - 1}x80 px\) is too small.*at least {TINY_NEED}x{TINY_NEED} px"),
    ([], r"env=folder needs env\.path=DIR"),
    (["env.path={ok}", "exploration.n_environments=4"], r"n_environments = 4, but the world has 3 images"),
    (["env.path={tmp}/nope"], r"nope does not exist"),
    (["env.path={ok}", "env.search_path={tmp}/nope"], r"search images \(search_path\).*nope does not exist"),
])
def test_folder_errors_are_one_clear_line(tmp_path, rng, overrides, message):
    ok = tmp_path / "ok"
    _mixed_folder(ok, rng)
    small = _bad_folder(tmp_path, rng)
    args = [a.format(ok=ok, small=small, tmp=tmp_path) for a in overrides]
    proc = _cli("env=folder", *args, *SMALL, f"hydra.run.dir={tmp_path / 'bad'}", cwd=tmp_path, timeout=120)
    assert re.search(message, _error_line(proc)), proc.stderr[-2000:]
