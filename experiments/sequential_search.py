"""Sequential visual search: success by saccade for several K on one learned model.

    python experiments/sequential_search.py [--env squares] [--path DIR] [--saccades all]
        [--n-environments N] [--n-saccades 20000] [--ks 1,2,3,5] [--n-trials 1000] [--extra-envs 4]
        [--diagnose] [--out sequential_search.npz]

Runs the pipeline once (paper retina; ``--env`` squares, noise, natural, textures or folder with
``--path DIR``; an image world explores all its images unless ``--n-environments`` says fewer),
then :func:`run_search` with ``max_saccades = K`` for each K on the run's own search environment
and key (K = 1 is checked against the run's metrics), and on ``--extra-envs`` further search
environments (an image world's are drawn from its images). Prints
``search_success_by_step`` per K and saves every trial to ``--out`` for analysis. With
``--diagnose``, replays the largest K's trials and reports where they fail (target ring, ties,
border, revisits, the model's probabilities) and the success of two other rules (inhibition of
return; candidates ranked once on the first view).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from sensorimotor_jax import pipeline
from sensorimotor_jax.environment import noise_environment
from sensorimotor_jax.exploration import quantise
from sensorimotor_jax.metrics import search_metrics
from sensorimotor_jax.retina import position_bounds, saccade_shifts_px
from sensorimotor_jax.search import SearchPolicy, SearchTrials, run_search, search_policy
from sensorimotor_jax.sensor import readout_tables, sense
from sensorimotor_jax.worlds import as_world


def _views(env, readout, centroids, layout, positions) -> np.ndarray:
    """(n, A) states at (n, 2) positions."""
    pos = jnp.asarray(positions, jnp.int32)
    return np.asarray(quantise(sense(readout, jnp.asarray(env)[None], jnp.zeros(len(pos), jnp.int32), pos),
                               centroids, layout))


def diagnose(trials: SearchTrials, env, readout, centroids, layout, policy: SearchPolicy, shifts) -> dict:
    """Per-trial diagnostics of K-saccade trials, replayed from their start and path.

    Returns (n,) arrays: ``ring`` of the target RF, ``p_target_rf`` (P(s_hat | state of the target RF,
    its saccade) at the start), ``p_chosen`` (the first choice's score), ``tied`` (the first choice's
    score is shared by the target RF, which lost the tie), ``masked`` (the border rule changed some
    choice), ``revisit`` (the path came back to a position) and ``positions`` (n, K + 1, 2).
    """
    cand, prob = np.asarray(policy.candidates), np.asarray(policy.prob)
    move = np.asarray(shifts)[np.asarray(policy.saccade)]
    path, start, target = np.asarray(trials.chosen_path), np.asarray(trials.start), np.asarray(trials.target)
    n, k = path.shape
    c_target = np.searchsorted(cand, np.asarray(trials.target_rf))
    last = np.array(env.shape) - layout.size_px
    pos, positions = start, [start]
    masked = np.zeros(n, bool)
    for j in range(k):
        moved = path[:, j] >= 0
        states = _views(env, readout, centroids, layout, pos)
        score = prob[np.arange(len(cand))[None], states[:, cand], target[:, None]]  # (n, C)
        dest = pos[:, None] + move[None]
        inside = ((dest >= 0) & (dest <= last)).all(axis=2)
        masked |= moved & ~inside[np.arange(n), np.argmax(score, axis=1)]
        if j == 0:
            p_target = score[np.arange(n), c_target]
            p_chosen = score.max(axis=1)
            tied = (p_target == p_chosen) & (cand[np.argmax(score, axis=1)] != np.asarray(trials.target_rf))
        c = np.searchsorted(cand, np.where(moved, path[:, j], cand[0]))
        pos = np.where(moved[:, None], pos + move[c], pos)
        positions.append(pos)
    positions = np.stack(positions, axis=1)
    revisit = np.zeros(n, bool)
    for j in range(1, k + 1):
        revisit |= (path[:, j - 1] >= 0) & (positions[:, :j] == positions[:, j : j + 1]).all(axis=2).any(axis=1)
    g = layout.grid
    rf = np.asarray(trials.target_rf)
    ring = np.maximum(np.abs(rf // g - g // 2), np.abs(rf % g - g // 2))
    return {"ring": ring, "p_target_rf": p_target, "p_chosen": p_chosen, "tied": tied, "masked": masked,
            "revisit": revisit, "positions": positions}


def simulate(trials: SearchTrials, env, readout, centroids, layout, policy: SearchPolicy, shifts, *,
             rule: str) -> tuple[np.ndarray, np.ndarray]:
    """Replay the trials' starts and targets under a policy rule. Returns (success, steps).

    rule: ``"model"`` (the module's rules), ``"inhibit_return"`` (also exclude saccades back to a
    position already visited), or ``"ranked"`` (rank the candidates once, on the first view, then
    foveate them in that order: the j-th saccade goes to the j-th ranked patch from wherever the
    retina is, skipping patches that no saccade of the set reaches or that leave the image).
    """
    cand, prob = np.asarray(policy.candidates), np.asarray(policy.prob)
    move = np.asarray(shifts)[np.asarray(policy.saccade)]
    allowed = {tuple(int(v) for v in m) for m in np.asarray(shifts)}
    start, target = np.asarray(trials.start), np.asarray(trials.target)
    n, k = np.asarray(trials.chosen_path).shape
    last = np.array(env.shape) - layout.size_px
    pos, visited = start, [start]
    done, steps = np.zeros(n, bool), np.zeros(n, np.int32)
    success = np.zeros(n, bool)
    order, tried = None, None  # "ranked": candidates by first-view score, and which were foveated
    for j in range(k):
        if rule == "ranked" and j > 0:
            dest = start[:, None] + move[order]  # (n, C, 2) the ranked patches' retina positions
            shift = dest - pos[:, None]
            ok = np.array([[tuple(v) in allowed for v in row] for row in shift])
            ok &= ((dest >= 0) & (dest <= last)).all(axis=2) & ~tried
            best = np.argmax(ok, axis=1)  # the first untried reachable ranked patch
            new = dest[np.arange(n), best]
            tried[np.arange(n), best] |= True
        else:
            states = _views(env, readout, centroids, layout, pos)
            score = prob[np.arange(len(cand))[None], states[:, cand], target[:, None]]
            dest = pos[:, None] + move[None]
            ok = ((dest >= 0) & (dest <= last)).all(axis=2)
            if rule == "inhibit_return":
                for v in visited:
                    ok &= ~(dest == v[:, None]).all(axis=2)
            best = np.argmax(np.where(ok, score, -np.inf), axis=1)
            new = pos + move[best]
            if rule == "ranked":  # first view: the ranking (stable: ties keep the lower RF first)
                order = np.argsort(-np.where(ok, score, -np.inf), axis=1, kind="stable")
                tried = np.zeros(order.shape, bool)
                tried[:, 0] = True
        moved = ~done & ok.any(axis=1)
        pos = np.where(moved[:, None], new, pos)
        visited.append(pos)
        steps += moved
        reached = _views(env, readout, centroids, layout, pos)[:, layout.fovea]
        success |= moved & (reached == target)
        done |= ~moved | success
    return success, steps


def report(trials: SearchTrials, diag: dict) -> None:
    """Print where the K-saccade trials fail."""
    success, uniform, steps = (np.asarray(x) for x in (trials.success, trials.uniform_target, trials.steps))
    k = np.asarray(trials.chosen_path).shape[1]
    fail = ~success
    print(f"failures within K = {k}: {fail.sum()} of {len(fail)}; uniform targets among them "
          f"{uniform[fail].mean():.3f}")
    for r in np.unique(diag["ring"]):
        m = (diag["ring"] == r) & ~uniform
        rates = [round(float(np.mean((success & (steps <= j))[m])), 3) for j in range(1, k + 1)]
        print(f"  non-uniform targets in ring {r}: {m.sum()} trials, success by step {rates}; "
              f"{(fail & (diag['ring'] == r)).sum()} failures")
    first_fail = ~(success & (steps == 1))
    for name in ("tied", "masked", "revisit"):
        print(f"  {name}: {diag[name][fail].mean():.3f} of failures, {diag[name][success].mean():.3f} of successes")
    pt, pc = diag["p_target_rf"], diag["p_chosen"]
    m = first_fail & ~uniform
    print(f"  first saccade failed, non-uniform targets ({m.sum()}): P(s_hat | target RF's state) median "
          f"{np.median(pt[m]):.3f}, below the chosen RF's in {np.mean(pt[m] < pc[m]):.3f} of them (the chosen "
          f"RF's median {np.median(pc[m]):.3f}); P(s_hat | target RF's state) = 0 in {np.mean(pt[m] == 0):.3f}")
    for lo_, hi_ in ((0, 0.5), (0.5, 0.9), (0.9, 1.01)):
        m = ~uniform & (pc >= lo_) & (pc < hi_)
        if m.any():
            print(f"  chosen P in [{lo_}, {min(hi_, 1)}): {m.sum()} non-uniform trials, first saccade succeeded "
                  f"{np.mean(~first_fail[m]):.3f}")


WORLDS = ("squares", "noise", "natural", "textures", "folder")


def world(name: str, path: str | None):
    """The ExperimentConfig.environment of ``--env`` (and ``--path`` for a folder)."""
    from sensorimotor_jax import image_worlds, images

    if name == "squares":
        return pipeline.ExperimentConfig().environment
    if name == "noise":
        return noise_environment
    if name == "folder":
        return image_worlds.image_folder(path, name="folder")
    return image_worlds.skimage_world(images.NATURAL_IMAGES if name == "natural" else images.TEXTURE_IMAGES, name)


def trial_keys(keys: pipeline.Keys, n_extra: int) -> tuple[list, list]:
    """(environment keys, search keys): the run's own search first, then ``n_extra`` more,
    all drawn from ``keys.extra``, which the run never uses."""
    k_env, k_search = jax.random.split(keys.extra)
    return ([keys.search_env, *jax.random.split(k_env, n_extra)],
            [keys.search, *jax.random.split(k_search, n_extra)])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", choices=WORLDS, default="squares")
    p.add_argument("--path", default=None, help="the folder of images, for --env folder")
    p.add_argument("--saccades", default="all")
    p.add_argument("--n-environments", type=int, default=None,
                   help="environments explored (default: 10 generated, or every image of an image world)")
    p.add_argument("--n-saccades", type=int, default=20_000)
    p.add_argument("--ks", default="1,2,3,5")
    p.add_argument("--n-trials", type=int, default=1000)
    p.add_argument("--extra-envs", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="sequential_search.npz")
    p.add_argument("--diagnose", action="store_true", help="replay the largest K's trials and report failures")
    args = p.parse_args(argv)
    ks = [int(k) for k in args.ks.split(",")]

    if args.env == "folder" and args.path is None:
        p.error("--env folder needs --path DIR")
    config = pipeline.ExperimentConfig(environment=world(args.env, args.path), saccades=args.saccades,
                                       n_environments=args.n_environments, n_saccades=args.n_saccades,
                                       search_trials=args.n_trials)
    key = jax.random.key(args.seed)
    t0 = time.perf_counter()
    res = pipeline.run(config, key, progress_bar=False)
    print(f"pipeline: {time.perf_counter() - t0:.0f}s; structure_recovery {res.metrics['structure_recovery']:.4f}, "
          f"search_success_rate (K = 1) {res.metrics['search_success_rate']:.4f}", flush=True)

    layout = config.layout
    keys = pipeline.stage_keys(key)
    readout = readout_tables(res.sensor, layout)
    centroids = tuple(jnp.asarray(c) for c in res.prototypes)
    shifts = jnp.asarray(saccade_shifts_px(layout, res.saccades))
    policy = search_policy(res.mutual_information, res.counts, layout, res.saccades)
    env_keys, search_keys = trial_keys(keys, args.extra_envs)
    search_world = as_world(config.environment)
    envs = [np.asarray(search_world.search_image(k)) for k in env_keys]  # an image world's: some of its images
    margin = int(np.abs(np.asarray(shifts)).max())
    lo = margin
    his = [tuple(int(v) for v in position_bounds(env.shape, layout, margin)[0]) for env in envs]
    saved = {"candidates": np.asarray(policy.candidates),
             "saccade": np.asarray(policy.saccade), "prob": np.asarray(policy.prob), "shifts": np.asarray(shifts),
             "saccades": res.saccades, "lo": lo, "hi": np.asarray(his)}
    saved.update({f"env{e}": env for e, env in enumerate(envs)})
    summary = {}
    for k in ks:
        t0 = time.perf_counter()
        per_env = []
        for e, (env, k_search, hi) in enumerate(zip(envs, search_keys, his, strict=True)):
            trials = jax.tree.map(np.asarray, run_search(k_search, jnp.asarray(env), readout, centroids, shifts, policy,
                                                         layout=layout, n_trials=args.n_trials, lo=lo,
                                                         hi=hi[0] if hi[0] == hi[1] else hi, max_saccades=k))
            per_env.append(trials)
            for name, value in trials._asdict().items():
                saved[f"k{k}_env{e}_{name}"] = value
        first = search_metrics(per_env[0])
        if k == 1:
            assert first["search_success_rate"] == res.metrics["search_success_rate"], "K = 1 is not the run's search"
        pooled = search_metrics(jax.tree.map(lambda *x: np.concatenate(x), *per_env))
        summary[k] = {"run_env": first, "pooled": pooled}
        print(f"K = {k} ({time.perf_counter() - t0:.0f}s): run env by step "
              f"{[round(x, 4) for x in first['search_success_by_step']]}; {len(envs)} envs x {args.n_trials} trials "
              f"by step {[round(x, 4) for x in pooled['search_success_by_step']]}, non-trivial "
              f"{[round(x, 4) for x in pooled['search_success_by_step_nontrivial']]}, uniform targets "
              f"{pooled['uniform_target_fraction']:.3f}", flush=True)
    if args.diagnose:
        k = max(ks)
        diags = [diagnose(t, env, readout, centroids, layout, policy, shifts) for t, env in zip(per_env, envs)]
        diag = {name: np.concatenate([d[name] for d in diags]) for name in diags[0]}
        pooled_trials = jax.tree.map(lambda *x: np.concatenate(x), *per_env)
        report(pooled_trials, diag)
        for rule in ("model", "inhibit_return", "ranked"):
            runs = [simulate(t, env, readout, centroids, layout, policy, shifts, rule=rule)
                    for t, env in zip(per_env, envs)]
            success, steps = (np.concatenate(x) for x in zip(*runs))
            if rule == "model":  # the replay is the library's search
                assert (success == pooled_trials.success).all() and (steps == pooled_trials.steps).all()
            nu = ~np.asarray(pooled_trials.uniform_target)
            print(f"  replay, rule {rule}: success by step "
                  f"{[round(float(np.mean(success & (steps <= j))), 4) for j in range(1, k + 1)]}, non-uniform "
                  f"{[round(float(np.mean((success & (steps <= j))[nu])), 4) for j in range(1, k + 1)]}")
        saved.update({f"diag_k{k}_{name}": value for name, value in diag.items()})
    saved["summary"] = json.dumps(summary)
    np.savez_compressed(args.out, **saved)
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
