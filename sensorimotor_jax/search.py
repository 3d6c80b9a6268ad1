"""Visual search: foveate a desired feature using the learned model alone.

For each candidate RF a (an RF that some saccade brings into the fovea), the agent
picks the saccade f(a) = argmax_q I(S^a; S^fovea | m_q), then the RF
a* = argmax_a P(s_hat | s^a_current, m_f(a)), and performs f(a*). A trial succeeds
if the fovea's state after the saccade is the desired state s_hat.

Sequential search (``max_saccades = K``; K = 1 is the paper's single saccade): after each
saccade the agent looks again and, unless the fovea now holds s_hat, picks the next a* from
the new view with the same rule. Rules:

* s_hat is fixed at the start (the target RF's patch in the world, as the fovea encodes it);
  any position whose foveal state is s_hat counts as success.
* The fovea's state before the first saccade is not looked at: every trial makes at least
  one saccade, as in the paper, so the first saccade of any K is the K = 1 trial.
* The retina stays on the environment: a candidate whose saccade would put any of the
  retina's pixels outside it scores -inf. From the start range [lo, hi] (which leaves room
  for every saccade) no candidate is excluded, so the first saccade is never restricted.
  A trial with no candidate left stops where it is.
* A trial stops at success or after K saccades; the policy is deterministic, so a trial may
  revisit a position (and then repeat its choices) until K.

Ties are broken deterministically: f(a) is the lowest saccade index among those with
equal MI, and a* the first candidate (lowest RF index) among equal probabilities.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray, UInt8

from sensorimotor_jax._checks import check_array, check_key, is_integer
from sensorimotor_jax.exploration import quantise, sample_positions
from sensorimotor_jax.information import predictive_block
from sensorimotor_jax.kmeans import nearest_prototype
from sensorimotor_jax.program_cache import stage
from sensorimotor_jax.retina import RetinaLayout, coupled_targets
from sensorimotor_jax.sensor import Readout, sense
from sensorimotor_jax.streaming import BlockRequest

__all__ = ["SearchPolicy", "SearchTrials", "kept_blocks", "search_policy", "run_search"]


class SearchPolicy(NamedTuple):
    """What the agent knows for the search, taken from its model.

    candidates: (C,) int32 RFs it can bring into the fovea.
    saccade: (C,) int32 f(a), the learned saccade for each candidate.
    prob: (C, N_max, N_fovea) float32 P(s^fovea_j | s^a_i, m_f(a)), rows padded with 0.
    """

    candidates: Int[Array, " c"]
    saccade: Int[Array, " c"]
    prob: Float[Array, "c n nf"]


class SearchTrials(NamedTuple):
    """Per-trial outcome ((n_trials,) unless noted).

    target_rf: RF whose content defines the desired foveal state.
    target: desired foveal state s_hat.
    chosen_rf: a* of the first saccade (-1 if no saccade could be made).
    reached: fovea state after the last saccade made (-1 if none was made).
    success: reached == target, i.e. success within ``max_saccades``.
    uniform_target: the target patch has one grey level only.
    start: (n_trials, 2) the retina's start position (top-left pixel).
    steps: saccades made, 1..K (0 only if no saccade stays on the environment); for a
      successful trial, the saccade that reached s_hat.
    chosen_path: (n_trials, K) a* of each saccade, -1 after the trial stopped.
    """

    target_rf: Int[Array, " n"]
    target: Int[Array, " n"]
    chosen_rf: Int[Array, " n"]
    reached: Int[Array, " n"]
    success: Bool[Array, " n"]
    uniform_target: Bool[Array, " n"]
    start: Int[Array, "n 2"]
    steps: Int[Array, " n"]
    chosen_path: Int[Array, "n k"]


def kept_blocks(layout: RetinaLayout) -> BlockRequest:
    """What :func:`search_policy` reads of a streamed table: per RF, the block into the fovea
    of its saccade of the largest MI into the fovea."""
    return BlockRequest(best_into=(layout.fovea,))


def search_policy(
    mutual_information: np.ndarray, counts: np.ndarray, layout: RetinaLayout, saccades: np.ndarray
) -> SearchPolicy:
    """Build the search policy from the learned MI and counts.

    The candidates are the RFs that some saccade of the set moves into the fovea (known
    from the layout: which RFs the agent "has a saccade for"); which saccade does it is
    learned from the MI, not read from the layout.

    Args:
      mutual_information: (Q, A, A) normalised MI.
      counts: (Q, S, S) transition counts.
      layout: the retina.
      saccades: (Q, 2) content displacements.

    Returns:
      A :class:`SearchPolicy`.

    Raises:
      ValueError: for saccades as :func:`~sensorimotor_jax.coupled_targets`, MI that is not a
        finite real (Q, A, A) array, or counts that are not (Q, S, S) counts (in the blocks read).
    """
    target = coupled_targets(layout, saccades)  # (Q, A)
    q, a, s = len(target), layout.n_rf, layout.total_states
    mi = np.asarray(check_array("mutual_information", mutual_information, (q, a, a), kinds="iuf"))
    if np.shape(counts) != (q, s, s):
        raise ValueError(f"counts must have shape (Q, S, S) = {(q, s, s)}; got {np.shape(counts)}.")
    fovea = layout.fovea
    candidates = np.flatnonzero((target == fovea).any(axis=0))
    saccade = np.argmax(mi[:, candidates, fovea], axis=0)
    n_max = max(layout.rf_n_states[a] for a in candidates)
    prob = np.zeros((len(candidates), n_max, layout.rf_n_states[fovea]), np.float32)
    for c, (a, q) in enumerate(zip(candidates, saccade)):
        block = predictive_block(counts, int(q), int(a), fovea, n_states=layout.rf_n_states)
        prob[c, : block.shape[0]] = np.asarray(block)
    # device_put, not jnp.asarray: that compiles a tiny program per host array.
    return SearchPolicy(*jax.device_put((candidates.astype(np.int32), saccade.astype(np.int32), prob)))


@functools.partial(stage, static_argnames=("layout", "n_trials", "lo", "hi", "max_saccades"))
def run_search(
    key: PRNGKeyArray,
    env: UInt8[Array, "h w"],
    readout: Readout,
    centroids: tuple[Float[Array, "rf k d"], ...],
    shifts_px: Int[Array, "q 2"],
    policy: SearchPolicy,
    *,
    layout: RetinaLayout,
    n_trials: int,
    lo: int,
    hi: int,
    max_saccades: int = 1,
) -> SearchTrials:
    """Run ``n_trials`` independent search trials in one environment.

    Each trial places the retina at a uniform random position, draws the target RF
    uniformly among the candidates, and encodes that RF's ground-truth patch as the
    fovea would (the fovea's pixel maps, order and prototypes). It then makes up to
    ``max_saccades`` saccades by the rules of the module docstring. The key is used
    as by the single-saccade search, so K = 1 gives the paper's trials and every K
    shares the start positions, targets and first saccade.

    Args:
      key: PRNG key.
      env: (H, W) environment (a fresh one, not explored).
      readout, centroids: sensor tables and prototypes.
      shifts_px: (Q, 2) sensor displacement of each saccade in pixels.
      policy: from :func:`search_policy`.
      layout, n_trials, lo, hi: static; [lo, hi]^2 is the start position range (hi an int), or
        [lo, hi[0]] x [lo, hi[1]] (hi a pair).
      max_saccades: static K >= 1, the most saccades per trial.

    Returns:
      :class:`SearchTrials`.

    Raises:
      ValueError: for K < 1, a start range that leaves the environment, or (from the
        shapes and dtypes alone: the values are traced) a bad key, environment or saccades.
    """
    check_key(key)
    check_array("env", env, (None, None), kinds="iuf")
    check_array("shifts_px", shifts_px, (None, 2), kinds="iu")
    if isinstance(max_saccades, bool | np.bool_) or not isinstance(max_saccades, int | np.integer) or max_saccades < 1:
        raise ValueError(f"max_saccades must be an integer >= 1 (1 is the paper's one saccade); got {max_saccades!r}.")
    max_saccades = int(max_saccades)
    h, w = env.shape
    hi_rc = (hi, hi) if is_integer(hi) else tuple(int(v) for v in hi)
    if not (0 <= lo <= hi_rc[0] <= h - layout.size_px and lo <= hi_rc[1] <= w - layout.size_px):
        raise ValueError(f"start range [lo, hi] = [{lo}, {hi}] must lie in [0, {h - layout.size_px}] x "
                         f"[0, {w - layout.size_px}] for a {layout.size_px}px retina on a {h}x{w} environment; use "
                         f"sensorimotor_jax.retina.position_bounds.")
    k_pos, k_rf = jax.random.split(key)
    pos = start = sample_positions(k_pos, n_trials, lo, hi if is_integer(hi) else hi_rc)
    which = jax.random.randint(k_rf, (n_trials,), 0, policy.candidates.shape[0])
    target_rf = policy.candidates[which]
    envs = env[None]
    zero = jnp.zeros((n_trials,), jnp.int32)
    rc = jnp.asarray(layout.rf_rowcol, jnp.int32)
    fovea_rc = rc[layout.fovea]
    rf = layout.rf_size

    def fovea_state(position):
        # Only the fovea (layer 0) is needed: sense and quantise that layer alone.
        fovea_readout = Readout(*(t[:1] for t in readout))
        return nearest_prototype(sense(fovea_readout, envs, zero, position)[0], centroids[0])[0]

    def view(position):
        return quantise(sense(readout, envs, zero, position), centroids, layout)  # (n, A)

    # The fovea over the target RF's patch sees exactly that patch.
    target_pos = pos + (rc[target_rf] - fovea_rc[None]) * rf
    target = fovea_state(target_pos)
    c_idx = jnp.arange(policy.candidates.shape[0])
    move_px = shifts_px[policy.saccade]  # (C, 2)
    last = jnp.asarray([h - layout.size_px, w - layout.size_px], jnp.int32)

    def saccade(current, position, active):
        """One look-and-move: (new position, a* or -1, whether it moved, reached state or -1)."""
        score = policy.prob[c_idx[None, :], current[:, policy.candidates], target[:, None]]  # (n, C)
        dest = position[:, None, :] + move_px[None]  # (n, C, 2)
        inside = jnp.all((dest >= 0) & (dest <= last[None, None]), axis=2)
        best = jnp.argmax(jnp.where(inside, score, -jnp.inf), axis=1)
        moved = active & inside.any(axis=1)
        new = jnp.where(moved[:, None], position + move_px[best], position)
        return new, jnp.where(moved, policy.candidates[best], -1), moved, fovea_state(new)

    pos, chosen_rf, moved, fovea = saccade(view(pos), pos, jnp.ones((n_trials,), bool))
    reached = jnp.where(moved, fovea, -1)
    steps = moved.astype(jnp.int32)
    path = jnp.full((n_trials, max_saccades), -1, jnp.int32).at[:, 0].set(chosen_rf)
    if max_saccades > 1:
        def body(k, carry):
            pos, reached, steps, stopped, path = carry
            pos, chosen, moved, fovea = saccade(view(pos), pos, ~stopped)
            reached = jnp.where(moved, fovea, reached)
            stopped = stopped | ~moved | (reached == target)
            return pos, reached, steps + moved, stopped, path.at[:, k].set(chosen)

        carry = (pos, reached, steps, ~moved | (reached == target), path)
        _, reached, steps, _, path = jax.lax.fori_loop(1, max_saccades, body, carry)
    patch_rows = target_pos[:, 0][:, None] + fovea_rc[0] * rf + jnp.arange(rf)[None]
    patch_cols = target_pos[:, 1][:, None] + fovea_rc[1] * rf + jnp.arange(rf)[None]
    patch = env[patch_rows[:, :, None], patch_cols[:, None, :]]
    uniform = jnp.all(patch == patch[:, :1, :1], axis=(1, 2))
    return SearchTrials(target_rf, target, chosen_rf, reached, reached == target, uniform, start, steps, path)
