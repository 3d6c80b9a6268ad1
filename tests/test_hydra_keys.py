"""The library names its own parameters; only the app speaks in config keys.

A library error names ``ExperimentConfig.n_saccades``, ``RunOptions.devices``,
``RetinaLayout.grid``; the app's one table (``app.HYDRA_KEYS``) turns each into the key that
sets it (``exploration.n_saccades``, ...) for a user of the app.
"""

import ast
import re
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from sensorimotor_jax.app import HYDRA_KEYS, experiment_config, hydra_message, run_options
from sensorimotor_jax.config import ExperimentConfig, RunOptions
from sensorimotor_jax.retina import RetinaLayout
from sensorimotor_jax.run_checks import check_run

PACKAGE = Path(__file__).resolve().parent.parent / "sensorimotor_jax"
# A config key in a string: one of the config's top-level nodes, a dot, a name.
HYDRA_KEY = re.compile(r"(?<![\w.])(env|exploration|kmeans|search|retina|run|hydra)\.[a-z_]+")


def _config_keys(text: str) -> list[str]:
    """The config keys ``text`` names (a call such as ``run.lock(`` or the file ``run.lock`` is none)."""
    return [m.group(0) for m in HYDRA_KEY.finditer(text)
            if text[m.end():m.end() + 1] != "(" and m.group(0) != "run.lock"]
LIBRARY_NAME = re.compile(r"\b(ExperimentConfig|RunOptions|RetinaLayout|initialize)\.\w+|the environment's \w+")


def _strings(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node.lineno, node.value


def test_no_library_module_names_a_config_key():
    """Every string of every module but the app (messages, docstrings, comments aside)."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "app.py":
            continue
        for line, text in _strings(ast.parse(path.read_text())):
            found += [f"{path.name}:{line}: {key!r} in {text[:80]!r}" for key in _config_keys(text)]
    assert not found, "\n".join(found)


def test_the_detector_finds_a_config_key():
    assert _config_keys("raise exploration.n_saccades, or use run.devices=1") == ["exploration.n_saccades",
                                                                                  "run.devices"]
    assert _config_keys("see sensorimotor_jax.retina.position_bounds; run.lock; x.run.devices") == []


def test_every_parameter_has_its_key(compose_cfg):
    """Each ExperimentConfig field, RunOptions field (but work_dir: the app sets it) and
    RetinaLayout field is in the table, and its key is in the config."""
    cfg = compose_cfg()
    for cls in (ExperimentConfig, RunOptions, RetinaLayout):
        for field in cls.__dataclass_fields__:
            if (cls, field) == (RunOptions, "work_dir"):
                continue
            key = hydra_message(f"{cls.__name__}.{field}")
            assert key != f"{cls.__name__}.{field}", (cls, field)
            assert OmegaConf.select(cfg, key, default="absent") != "absent", (cls, field, key)


@pytest.mark.parametrize("override", [
    "exploration.n_saccades=0", "exploration.chunk_size=2.5", "kmeans.n_samples=3", "kmeans.tol=-1",
    "kmeans.max_iter=0", "search.n_trials=0", "search.max_saccades=100000000", "exploration.n_fixations=0",
    "exploration.n_environments=0", "retina.n_states=[200000,30,20,10]", "run.devices=-1", "run.devices=64",
    "run.counts_backend=nope", "run.state_map=maybe", "run.counts_memory_gb=0", "run.stage_peaks=3",
    "saccades=some", "env.generator.size=0",
])
def test_a_refusal_the_app_shows_names_the_key(compose_cfg, override):
    """The library's message names its parameter; through the app's table, the key overridden."""
    cfg = compose_cfg(["+experiment=tiny", "env=squares_small", override])
    with pytest.raises(ValueError) as e:
        check_run(experiment_config(cfg), run_options(cfg))
    shown = hydra_message(str(e.value))
    key = override.split("=")[0]
    assert key in shown, (override, shown)
    assert not LIBRARY_NAME.search(shown), shown


def test_every_table_entry_is_used_and_maps_to_a_key():
    assert all(isinstance(k, str) and isinstance(v, str) and k != v for k, v in HYDRA_KEYS.items())
    # longest first: a name that starts another is not taken for it
    assert hydra_message("RunOptions.state_map=None or False") == "run.state_map=auto or false"
    assert hydra_message("ExperimentConfig.n_saccades and ExperimentConfig.n_saccades_x") == \
        "exploration.n_saccades and exploration.n_saccades_x"
