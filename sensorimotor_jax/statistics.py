"""Dependence estimators and tests for every block (q, a, b) of a count table, in one call.

Block ``(q, a, b)`` of the ``(Q, S, S)`` counts of :func:`sensorimotor_jax.transition_counts`
is the contingency table of RF a's state before saccade q against RF b's state after it.
:func:`block_statistics` returns, for all ``Q * A * A`` blocks at once (no loop over
blocks; jittable with ``n_states`` static):

* the plug-in mutual information (its normalised form ``I(a; b) / H(b)``, the paper's
  estimator, is :func:`sensorimotor_jax.normalized_mutual_information`'s, computed once a run);
* the Miller-Madow bias-corrected mutual information and its normalised form;
* the G (log-likelihood ratio) test of independence: ``G = 2 N I``, its degrees of
  freedom, p-value, log p-value and normal score.

Every statistic uses the block's own marginals and total, so any non-negative table
works.

Notation for one block: ``n_ij`` its cells, ``n_i`` / ``n_j`` its row / column sums,
``N`` its total, ``K_a`` / ``K_b`` the numbers of non-zero rows / columns (states of a /
b observed), ``K_ab`` the number of non-zero cells; entropies in nats.

Counts are validated as in :mod:`sensorimotor_jax.information` (shape; a concrete array
holding a negative, non-finite or fractional count is refused with a ``ValueError``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import gammaln, log_ndtr, ndtri
from jaxtyping import Array, Bool, Float, Int

from sensorimotor_jax.information import _check_counts, membership
from sensorimotor_jax.program_cache import stage

__all__ = ["BlockStatistics", "benjamini_yekutieli", "benjamini_yekutieli_cutoff", "block_statistics"]

_HI = jax.lax.Precision.HIGHEST  # float32 sums, never TF32 / bf16 passes on GPU / TPU


class BlockStatistics(NamedTuple):
    """Estimators and tests for every block; every field is (Q, A, A) and never NaN.

    Blocks of a saccade never performed (N = 0) are 0, with p = 1.
    """

    nmi_miller_madow: Float[Array, "q rf rf"]  # mi_miller_madow / H_MM(b), in [-1, 1]; 0 where K_b <= 1
    mi: Float[Array, "q rf rf"]  # plug-in I(a; b) in nats, = g / (2 N)
    mi_miller_madow: Float[Array, "q rf rf"]  # mi + (K_a + K_b - K_ab - 1) / (2 N); may be < 0
    g: Float[Array, "q rf rf"]  # G = 2 sum n_ij log(n_ij N / (n_i n_j)) >= 0
    dof: Int[Array, "q rf rf"]  # (K_a - 1)(K_b - 1); 0: nothing to test (G = 0, p = 1, z = 0)
    p_value: Float[Array, "q rf rf"]  # chi2 survival P(chi2_dof >= G); underflows to 0 past ~1e-38
    log_p: Float[Array, "q rf rf"]  # log p_value, finite and accurate far past the underflow
    z: Float[Array, "q rf rf"]  # normal score: P(Z >= z) = p_value; 0 where dof = 0


def block_statistics(counts: Int[Array, "q s s"], n_states: Sequence[int]) -> BlockStatistics:
    """All dependence estimators and G tests of every block (q, a, b), from the counts.

    Definitions (per block; ``N > 0``, else every field is 0 and ``p_value`` is 1):

    * ``mi = sum_ij (n_ij / N) log(n_ij N / (n_i n_j))``; ``g = 2 N mi``.
    * Miller-Madow: each plug-in entropy gains ``(K - 1) / (2N)``, with K its number of
      observed values, so ``mi_miller_madow = H_MM(a) + H_MM(b) - H_MM(a, b) = mi +
      (K_a + K_b - K_ab - 1) / (2N)`` (not clipped: it is about 0 on average for
      independent states, and can be negative); ``nmi_miller_madow = mi_miller_madow /
      (H(b) + (K_b - 1) / (2N))``, at most 1 by construction, clipped below at -1; 0 where
      ``K_b <= 1``, with ``H(b) = -sum_j (n_j / N) log(n_j / N)``.
    * ``dof = (K_a - 1)(K_b - 1)``, from the states observed in the block (as
      ``scipy.stats.chi2_contingency`` on the table without its empty rows and columns).
    * ``p_value = P(chi2_dof >= g) = Q(dof / 2, g / 2)``, the regularised upper incomplete
      gamma function, and ``log_p`` its log, finite however small p is (``g`` up to 1e37).
      Both come from the power series below ``g = dof`` and Legendre's continued fraction
      above, with the prefactor ``x^a e^-x / Gamma(a)`` formed without cancellation, rather
      than from ``jax.scipy.special.gammaincc``, which underflows past 1e-38 and whose
      float32 prefactor loses 1e-3 relative at dof ~ 3000.
    * ``z``: the normal score with ``P(Z >= z) = p_value``, from ``log_p`` (or from the lower
      tail ``log P(chi2_dof <= g)`` where p > 1/2) by Newton steps on ``log_ndtr``, so it
      stays exact where p underflows (z up to ~1e19). In the far lower tail (``P(chi2_dof <=
      g) < 1.2e-38``, e.g. ``g = 0``, where z would be -inf) it is clamped at -13.0.
    * Where ``dof = 0`` nothing is tested: ``g = 0``, ``p_value = 1``, ``log_p = 0`` and
      ``z = 0`` (not -inf, so that JSON and means take it).

    ``g`` is summed as ``2 sum e_ij phi(n_ij / e_ij)`` with ``e_ij = n_i n_j / N`` and
    ``phi(r) = r log r - r + 1 >= 0`` (the same sum, since the ``n_ij - e_ij`` add to 0),
    so cells do not cancel: near independence, where G is small and the plain float32 sum of
    ``n_ij log(n_ij / e_ij)`` is off by tens at 1e9 transitions, float32 keeps ``g`` to an
    absolute error growing like sqrt(N) (about 1e-4 at N = 1e6 and 5e-3 at N = 1e9 for a
    10 x 10 block); elsewhere to about 1e-5 relative. Given ``g``, ``log_p`` and ``z`` are
    accurate to about 3e-6 relative (tested against scipy and the closed forms of the chi2
    tail for dof 1 to 3481, log p down to -1e9).

    Args:
      counts: (Q, S, S) non-negative integer counts (int, or float holding whole numbers).
      n_states: A ints (static under jit).

    Returns:
      :class:`BlockStatistics` of (Q, A, A) float32 arrays (``dof`` int32).
    """
    _check_counts(counts, n_states)
    return _block_statistics(counts.astype(jnp.float32), n_states=tuple(int(n) for n in n_states))


@functools.partial(stage, static_argnames="n_states")
def _block_statistics(n, *, n_states):
    """block_statistics of checked float32 counts."""
    member = jnp.asarray(membership(n_states))  # (S, A)
    rf = np.repeat(np.arange(len(n_states)), n_states)  # (S,) RF of each state
    one = jnp.float32(1.0)
    row = jnp.einsum("qst,tb->qsb", n, member, precision=_HI)  # (Q, S, A): n_i of block (q, rf(s), b)
    col = jnp.einsum("sa,qst->qat", member, n, precision=_HI)  # (Q, A, S): n_j of block (q, a, rf(t))
    total = jnp.einsum("sa,qsb->qab", member, row, precision=_HI)  # (Q, A, A): N
    n_i, n_j, n_all = row[:, :, rf], col[:, rf, :], total[:, rf][:, :, rf]  # (Q, S, S) each
    seen = n > 0
    expected = n_i * (n_j / jnp.maximum(n_all, one))
    ratio = (n / jnp.maximum(n_i, one)) * (n_all / jnp.maximum(n_j, one))  # n_ij / e_ij, formed before the log
    dev = jnp.where(seen, expected * _phi(jnp.where(seen, ratio, one) - one), expected)

    def block_sum(x):  # (Q, S, S) -> (Q, A, A)
        return jnp.einsum("sa,qst,tb->qab", member, x, member, precision=_HI)

    k_ab = block_sum(seen.astype(jnp.float32))
    k_a = jnp.einsum("sa,qsb->qab", member, (row > 0).astype(jnp.float32), precision=_HI)
    k_b = jnp.einsum("qat,tb->qab", (col > 0).astype(jnp.float32), member, precision=_HI)
    dof = jnp.maximum(k_a - one, 0.0) * jnp.maximum(k_b - one, 0.0)
    tested = dof > 0
    g = jnp.where(tested, 2.0 * block_sum(dev), 0.0)

    has = total > 0
    two_n = 2.0 * jnp.maximum(total, one)
    mi = jnp.where(tested, g / two_n, 0.0)
    p_col = col / jnp.maximum(total[:, :, rf], one)  # (Q, A, S)
    h_terms = jnp.where(col > 0, -p_col * jnp.log(jnp.where(col > 0, p_col, one)), 0.0)
    h_b = jnp.einsum("qat,tb->qab", h_terms, member, precision=_HI)
    varies = k_b > 1  # H(b) > 0 exactly; the float sum can leave ~1e-7 where K_b = 1
    mi_mm = jnp.where(has, mi + (k_a + k_b - k_ab - one) / two_n, 0.0)
    h_b_mm = h_b + (k_b - one) / two_n
    nmi_mm = jnp.clip(jnp.where(varies, mi_mm / jnp.where(varies, h_b_mm, one), 0.0), -1.0, 1.0)
    p, log_p, z = _chi2_test(g, dof)
    return BlockStatistics(nmi_mm, mi, mi_mm, g, dof.astype(jnp.int32), p, log_p, z)


# ----------------------------------------------------------------- special functions
def _poly(u, coefs):
    """sum_k coefs[k] u^k by Horner."""
    out = jnp.zeros_like(u)
    for c in reversed(coefs):
        out = out * u + c
    return out


_SERIES = 0.3  # |u| below which the Taylor series replace the direct forms (16 terms: < 1e-9 relative)
_LOG1PMX = [(-1.0) ** (k + 1) / k for k in range(2, 18)]  # log(1+u) - u = u^2 sum_k c_k u^(k-2)
_PHI = [(-1.0) ** k / (k * (k - 1)) for k in range(2, 18)]  # (1+u) log(1+u) - u = u^2 sum_k c_k u^(k-2)


def _log1pmx(u):
    """log(1 + u) - u for u > -1, accurate to float32 rounding near u = 0."""
    small = jnp.abs(u) < _SERIES
    us = jnp.where(small, u, 0.0)
    return jnp.where(small, us * us * _poly(us, _LOG1PMX), jnp.log1p(u) - u)


def _phi(u):
    """(1 + u) log(1 + u) - u >= 0 for u > -1, accurate to float32 rounding near u = 0."""
    small = jnp.abs(u) < _SERIES
    us = jnp.where(small, u, 0.0)
    return jnp.maximum(jnp.where(small, us * us * _poly(us, _PHI), (1.0 + u) * jnp.log1p(u) - u), 0.0)


def _stirling_error(a):
    """lgamma(a) - (a - 1/2) log a + a - log(2 pi) / 2, for a >= 1/2."""
    big = a >= 10.0
    ab = jnp.where(big, a, 10.0)
    inv2 = 1.0 / (ab * ab)
    series = _poly(inv2, [1.0 / 12, -1.0 / 360, 1.0 / 1260, -1.0 / 1680]) / ab
    direct = gammaln(a) - (a - 0.5) * jnp.log(a) + a - 0.5 * math.log(2.0 * math.pi)
    return jnp.where(big, series, direct)


_MAX_TERMS = 4096  # series / continued-fraction terms at most (~5 sqrt(dof / 2) needed): dof up to ~1e6
_TOL = 2.5e-7  # converged: last term / change below two float32 ulps of 1


def _log_prefactor(a, x):
    """log(x^a e^-x / Gamma(a)) for a >= 1/2, x >= 0 (-inf at x = 0), as a (log r - r + 1) +
    log(a / 2 pi) / 2 - stirling_error(a) with r = x / a: no large terms cancel. Near r = 1 the
    bracket is log1pmx(r - 1) from (x - a) / a; elsewhere log r is taken of r itself, which stays
    exact for x << a where 1 + (x - a) / a would not."""
    u = (x - a) / a
    r = x / a
    bracket = jnp.where(jnp.abs(u) < _SERIES, _log1pmx(u), jnp.log(r) - u)
    return a * bracket + 0.5 * jnp.log(a / (2.0 * math.pi)) - _stirling_error(a)


def _lower_series(a, x):
    """sum_n x^n / ((a+1)...(a+n)), so that P(a, x) = prefactor * series / a (used for x < a)."""

    def step(carry):
        i, term, total = carry
        term = term * (x / (a + i))
        return i + 1.0, term, total + term

    def more(carry):
        i, term, total = carry
        return (i < _MAX_TERMS) & jnp.any(term > _TOL * total)

    one = jnp.ones_like(x)
    return jax.lax.while_loop(more, step, (jnp.float32(1.0), one, one))[2]


def _upper_fraction(a, x):
    """Legendre's continued fraction h = Gamma(a, x) e^x x^-a (modified Lentz; used for x >= a).
    Each element stops at its own convergence: going on would random-walk h by float32 rounding."""
    tiny = jnp.float32(1e-30)
    b = x + 1.0 - a
    d = 1.0 / b

    def step(carry):
        i, b, c, d, h, done = carry
        an = -i * (i - a)
        b = b + 2.0
        d = an * d + b
        d = 1.0 / jnp.where(jnp.abs(d) < tiny, tiny, d)
        c = b + an / c
        c = jnp.where(jnp.abs(c) < tiny, tiny, c)
        delta = d * c
        return i + 1.0, b, c, d, jnp.where(done, h, h * delta), done | (jnp.abs(delta - 1.0) <= _TOL)

    def more(carry):
        return (carry[0] < _MAX_TERMS) & ~jnp.all(carry[5])

    init = (jnp.float32(1.0), b, jnp.full_like(x, 1.0 / tiny), d, d, jnp.zeros(x.shape, bool))
    return jax.lax.while_loop(more, step, init)[4]


def _log_gamma_tails(a, x):
    """(log Q(a, x), log P(a, x)): logs of the regularised upper and lower incomplete gamma
    functions, each to about 1e-6 relative however small (no underflow), for a >= 1/2, x >= 0."""
    below = x < a
    log_pref = _log_prefactor(a, x)
    series = _lower_series(a, jnp.where(below, x, 0.0))
    frac = _upper_fraction(a, jnp.where(below, 2.0 * a + 10.0, x))  # a value where it converges at once
    log_lower = log_pref + jnp.log(series / a)
    log_upper = log_pref + jnp.log(frac)
    log_q = jnp.where(below, jnp.log1p(-jnp.exp(log_lower)), log_upper)
    log_p = jnp.where(below, log_lower, jnp.log1p(-jnp.exp(log_upper)))
    return jnp.minimum(log_q, 0.0), jnp.minimum(log_p, 0.0)


_LOG_SMALL = math.log(1e-30)  # below this log p, z starts from the tail asymptote instead of ndtri
_LOG_TINY = math.log(np.finfo(np.float32).tiny)  # the lower tail's clamp: z >= -13.0


def _normal_score(log_p):
    """t >= 0 with log P(Z >= t) = log_p, for log_p <= log(1/2): ndtri or the Mills-ratio asymptote,
    then three Newton steps on log_ndtr (float32 rounding for any finite log_p)."""
    far = log_p < _LOG_SMALL
    lf = jnp.maximum(jnp.where(far, log_p, -100.0), -1e37)  # log_p = -inf (g past float32) stays finite
    t_far = jnp.sqrt(-2.0 * lf - jnp.log(-4.0 * math.pi * lf))
    t = jnp.where(far, t_far, -ndtri(jnp.clip(jnp.exp(log_p), 1e-30, 0.5)))
    polish = log_p > -1e15  # beyond, the asymptote is exact in float32 (and t^2 would overflow)
    tp = jnp.where(polish, t, 1.0)
    for _ in range(3):
        log_sf = log_ndtr(-tp)
        tp = tp + (log_sf - log_p) * _mills_ratio(tp, log_sf)
    return jnp.maximum(jnp.where(polish, tp, t), 0.0)


def _mills_ratio(t, log_sf):
    """P(Z >= t) / pdf(t) for t >= 0 from log_sf = log P(Z >= t) below 8; else its continued fraction
    1 / (t + 1 / (t + 2 / (t + ...))) (the direct ratio of two tiny numbers loses all digits)."""
    big = t >= 8.0
    tb = jnp.where(big, t, 8.0)
    cf = tb
    for k in range(12, 0, -1):
        cf = tb + k / cf
    ts = jnp.where(big, 0.0, t)
    direct = jnp.exp(jnp.where(big, 0.0, log_sf) + 0.5 * ts * ts + 0.5 * math.log(2.0 * math.pi))
    return jnp.where(big, 1.0 / cf, direct)


def _chi2_test(g, dof):
    """(p, log p, z) of G against chi2_dof, elementwise; p = 1, log p = 0, z = 0 where dof = 0."""
    tested = dof > 0
    a = jnp.where(tested, 0.5 * dof, 1.0)
    x = jnp.where(tested, 0.5 * g, 0.0)
    log_upper, log_lower = _log_gamma_tails(a, x)
    upper_side = log_upper <= log_lower  # p <= 1/2: z >= 0
    t = _normal_score(jnp.where(upper_side, log_upper, jnp.maximum(log_lower, _LOG_TINY)))
    z = jnp.where(upper_side, t, -t)
    return (jnp.where(tested, jnp.exp(log_upper), 1.0), jnp.where(tested, log_upper, 0.0), jnp.where(tested, z, 0.0))


# ----------------------------------------------------------------- multiple testing
def benjamini_yekutieli(
    p_values: Float[Array, "..."], *, alpha: float = 0.01, tested: Bool[Array, "..."] | None = None
) -> Bool[Array, "..."]:
    """Which hypotheses the Benjamini-Yekutieli step-up procedure rejects at FDR level ``alpha``.

    With the m tested p-values sorted, ``p_(1) <= ... <= p_(m)``, it rejects the k
    smallest for the largest k with ``p_(k) <= k alpha / (m c(m))``, ``c(m) = sum_{i<=m}
    1/i`` (valid under any dependence between the tests). Same decisions as
    ``scipy.stats.false_discovery_control(p, method="by") <= alpha``, exactly for concrete
    inputs (float64 thresholds, from :func:`benjamini_yekutieli_cutoff`). Jittable: under
    tracing the thresholds are in the p-values' float dtype (float32 without x64), which
    can misjudge a p-value that sits at its threshold.

    Args:
      p_values: p-values of any shape, in [0, 1].
      alpha: false discovery rate, in (0, 1).
      tested: optional bool mask of the same shape: only these count as hypotheses
        (m = tested.sum()); the others are never rejected.

    Returns:
      bool array of the shape of ``p_values``.

    Raises:
      ValueError: for p-values that are not real numbers in [0, 1], ``alpha`` outside (0, 1),
        or a ``tested`` that is not a bool array of their shape.
    """
    if not isinstance(alpha, jax.core.Tracer) and not 0.0 < float(alpha) < 1.0:
        raise ValueError(f"alpha must be in (0, 1); got {alpha!r}.")
    if not isinstance(p_values, jax.core.Tracer):
        host = np.asarray(p_values)
        if host.dtype.kind not in "iuf":
            raise ValueError(f"p_values must be a real (integer or float) array; got dtype {host.dtype}.")
        bad = ~((host >= 0) & (host <= 1))  # NaN too
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"p_values{list(idx)} = {host[idx]} is not a probability in [0, 1].")
    p = jnp.asarray(p_values)
    if not jnp.issubdtype(p.dtype, jnp.floating):
        p = p.astype(jnp.float32)
    mask = jnp.ones(p.shape, bool) if tested is None else jnp.asarray(tested)
    if mask.shape != p.shape or mask.dtype != bool:
        raise ValueError(f"tested must be a bool array of shape {p.shape}; got {mask.dtype} {mask.shape}.")
    if not any(isinstance(x, jax.core.Tracer) for x in (p_values, tested, alpha)):
        # Concrete: exactly, in float64 (float32 thresholds misjudge p-values at them once m is large).
        host, keep = np.asarray(p_values, np.float64), np.asarray(mask)
        cutoff = benjamini_yekutieli_cutoff(host[keep & (host <= alpha)], int(keep.sum()), alpha=float(alpha))
        return jnp.asarray(keep & (host <= cutoff))
    return _by(p.ravel(), mask.ravel(), alpha).reshape(p.shape)


def benjamini_yekutieli_cutoff(candidates, n_tested: int, *, alpha: float = 0.01) -> float:
    """The Benjamini-Yekutieli step-up procedure from the only p-values it can reject, exactly.

    Every p-value it rejects is at most ``k alpha / (m c(m)) <= alpha``, so the tested
    p-values at most ``alpha`` (their ranks among them are their ranks among all m) and the
    number m of tested hypotheses decide it. The thresholds are formed in float64 with
    ``c(m) = sum_{i<=m} 1/i`` summed in float64, as ``scipy.stats.false_discovery_control``
    does; the hypotheses then rejected are the tested ones with ``p <= cutoff``. Host
    NumPy, for statistics read slab by slab (:func:`~sensorimotor_jax.coupling_metrics`).

    Args:
      candidates: the tested p-values ``<= alpha``, any order, any shape.
      n_tested: m, every tested hypothesis (the candidates among them).
      alpha: false discovery rate, in (0, 1).

    Returns:
      The cutoff, a p-value of ``candidates``; -inf when nothing is rejected.
    """
    p = np.sort(np.asarray(candidates, np.float64).ravel())
    m = int(n_tested)
    if not p.size or m < 1:
        return -np.inf
    if p.size > m or p[-1] > alpha:
        raise ValueError(f"the candidates must be at most alpha = {alpha} and no more than the {m} tests; got "
                         f"{p.size} up to {p[-1]}.")
    k = np.arange(1, p.size + 1, dtype=np.float64)
    below = np.flatnonzero(p <= k * alpha / (m * _harmonic(m)))
    return float(p[below[-1]]) if below.size else -np.inf


def _harmonic(m: int, block: int = 1 << 22) -> float:
    """sum_{i<=m} 1/i in float64: as one NumPy sum up to ``block`` terms, in blocks beyond."""
    return float(sum(np.sum(1.0 / np.arange(i, min(i + block, m + 1), dtype=np.float64))
                     for i in range(1, m + 1, block)))


@stage
def _by(p, keep, alpha):
    """benjamini_yekutieli of checked flat arrays."""
    if not p.size:
        return keep
    k = jnp.arange(1, p.size + 1, dtype=p.dtype)
    m = jnp.sum(keep)
    c_m = jnp.cumsum(1.0 / k)[jnp.maximum(m - 1, 0)]
    ordered = jnp.sort(jnp.where(keep, p, jnp.inf))
    below = ordered <= k * alpha / (jnp.maximum(m, 1) * c_m)
    n_reject = jnp.max(jnp.where(below, k, 0.0)).astype(jnp.int32)
    cutoff = jnp.where(n_reject > 0, ordered[jnp.maximum(n_reject - 1, 0)], -jnp.inf)
    return keep & (p <= cutoff)
