"""experiments/scaling_study.py: its pure parts (power-law fit, skip key, tree state, memory_q check).

The subprocess runs themselves are not tested here (minutes each); the script's docstring
gives the tiny command that exercises them end to end.
"""

import importlib.util
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("scaling_study_script", ROOT / "experiments" / "scaling_study.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("seed", range(5))
def test_fit_power_law_matches_polyfit(study, seed):
    rng = np.random.default_rng([21, seed])
    b, c = rng.uniform(-1, 3), rng.uniform(0.01, 100)
    x = rng.uniform(1, 500, size=rng.integers(2, 9))
    y = c * x**b * np.exp(rng.normal(0, 0.3, size=x.size))  # noisy: the fit is a real least squares
    got_b, got_c = study.fit_power_law(x.tolist(), y.tolist())
    want_b, want_log_c = np.polyfit(np.log(x), np.log(y), 1)
    assert got_b == pytest.approx(want_b, rel=1e-9, abs=1e-12)
    assert math.log(got_c) == pytest.approx(want_log_c, rel=1e-9, abs=1e-9)


def test_fit_power_law_exact_and_degenerate(study):
    x = [49, 81, 121, 225, 441]
    assert study.fit_power_law(x, [3.0 * a**1.5 for a in x]) == pytest.approx((1.5, 3.0))
    # a missing (None), zero or NaN point is left out, not fitted as log 0
    assert study.fit_power_law(x + [500, 600, 700], [2.0 * a for a in x] + [None, 0.0, float("nan")]) == \
        pytest.approx((1.0, 2.0))
    assert all(math.isnan(v) for v in study.fit_power_law([49], [1.0]))
    assert all(math.isnan(v) for v in study.fit_power_law([49, 49], [1.0, 2.0]))  # one distinct x


def test_skip_key(study):
    overrides = ["+experiment=scale_r9", "saccades=all", "exploration.n_saccades=2000"]
    tree = {"commit": "a" * 40, "dirty": False}
    key = study.point_key(overrides)
    rows = [{"point": key, **tree, "wall_s": 1.0}]
    assert study.is_done(rows, study.point_key(list(overrides)), tree)
    assert not study.is_done(rows, key, {**tree, "commit": "b" * 40})
    assert not study.is_done(rows, key, {**tree, "dirty": True})
    assert not study.is_done(rows, study.point_key(overrides + ["search.n_trials=200"]), tree)
    assert not study.is_done(rows, study.point_key(overrides[::-1]), tree)  # Hydra's order can matter
    assert not study.is_done(rows, study.point_key(overrides, warm=True), tree)
    assert not study.is_done(rows, study.point_key(overrides, {"XLA_FLAGS": "x"}), tree)
    assert study.point_key(overrides, {"A": "1", "B": "2"}) == study.point_key(overrides, {"B": "2", "A": "1"})
    # a rerun (new commit, or --force) replaces the point's row; other points stay
    other = {"point": study.point_key(["retina=paper"]), **tree}
    merged = study.merge_row(rows + [other], {"point": key, "commit": "b" * 40, "dirty": False, "wall_s": 2.0})
    assert [r.get("wall_s") for r in merged if r["point"] == key] == [2.0] and other in merged


def test_tree_state_ignores_the_output_folder(study, tmp_path):
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "code.py").write_text("x = 1\n")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "scaling.csv").write_text("old\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "init")
    head = subprocess.run(["git", "-C", str(tmp_path), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    assert study.tree_state(tmp_path, exclude=tmp_path / "out") == {"commit": head, "dirty": False}
    (tmp_path / "out" / "scaling.csv").write_text("new\n")  # the study writing its own results
    (tmp_path / "out" / "scaling.md").write_text("new\n")
    assert study.tree_state(tmp_path, exclude=tmp_path / "out") == {"commit": head, "dirty": False}
    assert study.tree_state(tmp_path)["dirty"]  # without the exclusion it is a change
    (tmp_path / "code.py").write_text("x = 2\n")
    assert study.tree_state(tmp_path, exclude=tmp_path / "out") == {"commit": head, "dirty": True}
    assert study.tree_state(tmp_path / "nowhere") == {"commit": "unknown", "dirty": True}


def test_memory_q_streams_both_sets_at_15_and_21(study):
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from sensorimotor_jax.retina import saccade_set
    from sensorimotor_jax.streaming import slab_memory

    args = study.parse_args([])
    assert args.q_sizes == [15, 21] and args.q_memory_gb == 0.25 and set(args.series) == {"main", "memory_q"}
    slabs = study.check_memory_q(args.q_sizes, args.q_memory_gb)
    for size, slab in slabs.items():
        lay = instantiate(OmegaConf.load(ROOT / "conf" / "retina" / f"r{size}.yaml"))
        assert lay.n_rf == size * size
        # the slab is the largest whose counting fits the budget (at least one saccade), below layer1's Q
        assert slab == 1 or slab_memory(slab, lay.total_states) <= args.q_memory_gb * 2**30
        assert slab_memory(slab + 1, lay.total_states) > args.q_memory_gb * 2**30
        assert slab < len(saccade_set(lay, "layer1")) < len(saccade_set(lay, "all"))
    with pytest.raises(ValueError, match="lower --q-memory-gb"):
        study.check_memory_q([7], 0.25)  # 7x7's layer1 table (8 x 860^2) fits 0.25 GiB: it would not stream
