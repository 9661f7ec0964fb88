"""Statistics of the out-of-distribution benchmark over objects (pure NumPy/SciPy, no I/O).

Every function takes per-object values, one number per test object, in the unit of what it
summarises: in the benchmark, coverage in percent (0..100) of the object's observable surface
after a number of next-best views, each the mean over that object's episodes. The object is the
unit of replication: intervals are over objects, not over episodes, because the question is how
a planner does on an object it has never seen, and the episodes of one object are not independent
of each other.
"""

from __future__ import annotations

import math

import numpy as np

# the benchmark's defaults (docs/evaluation.md, "Out-of-distribution benchmark")
LEVEL = 0.95          # interval coverage
RESAMPLES = 10_000    # paired bootstrap resamples of the objects
SEED = 0              # the bootstrap's random generator (numpy default_rng)
TIE_POINTS = 0.1      # |a - b| <= this many percentage points of coverage: a tie
WITHIN_POINTS = 1.0   # a - b >= -this: within a point of the baseline (issue 32's target)


def _values(x, name: str = "values") -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.size == 0:
        raise ValueError(f"{name}: empty (one value per object is needed)")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: {int((~np.isfinite(a)).sum())} value(s) are NaN or infinite")
    return a


def mean_ci(x, level: float = LEVEL) -> tuple[float, float, float]:
    """(mean, low, high): the mean of the per-object values ``x`` (e.g. coverage in %) and its
    two-sided ``level`` Student-t interval, mean ± t(1 - (1 - level)/2, n - 1) · s / √n with s the
    sample standard deviation (ddof 1). Same unit as ``x``. One value: the interval is that value
    (no spread can be estimated; the report shows n)."""
    from scipy import stats

    a = _values(x)
    m = float(a.mean())
    if a.size < 2:
        return m, m, m
    half = float(stats.t.ppf(0.5 + level / 2, a.size - 1)) * float(a.std(ddof=1)) / math.sqrt(a.size)
    return m, m - half, m + half


def paired_bootstrap(a, b, resamples: int = RESAMPLES, seed: int = SEED,
                     level: float = LEVEL) -> tuple[float, float, float]:
    """(mean difference, low, high) of ``a - b`` over paired per-object values (object i of ``a``
    and of ``b`` are the same object; e.g. a planner's coverage in % and ``unknown_voxels``'): the
    observed mean of the differences and the percentile interval of the mean difference over
    ``resamples`` bootstrap resamples of the objects (drawn with replacement, the pairs kept
    together) by ``numpy.random.default_rng(seed)``. In percentage points when ``a`` and ``b`` are
    in %. The same inputs and seed give the same interval."""
    a, b = _values(a, "a"), _values(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"paired values: {a.size} against {b.size} (one pair per object)")
    d = a - b
    m = float(d.mean())
    if d.size < 2:
        return m, m, m
    rng = np.random.default_rng(seed)
    means = np.empty(int(resamples))
    chunk = max(1, 2_000_000 // d.size)          # bounded memory for any number of objects
    for s in range(0, int(resamples), chunk):
        n = min(chunk, int(resamples) - s)
        means[s:s + n] = d[rng.integers(0, d.size, size=(n, d.size))].mean(1)
    alpha = (1 - level) / 2
    lo, hi = np.quantile(means, [alpha, 1 - alpha])
    return m, float(lo), float(hi)


def win_tie_loss(a, b, tie: float = TIE_POINTS) -> tuple[int, int, int]:
    """(wins, ties, losses) of ``a`` against ``b`` over paired per-object values: a tie when
    |a_i - b_i| <= ``tie`` (percentage points when in %), a win when a_i - b_i > ``tie``, a loss
    when a_i - b_i < -``tie``. The three add up to the number of objects."""
    a, b = _values(a, "a"), _values(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"paired values: {a.size} against {b.size} (one pair per object)")
    d = a - b
    # a difference within float rounding of the tie margin is a tie (0.1 is not exact in binary)
    tol = float(tie) + 1e-9 * max(1.0, float(np.abs(a).max()), float(np.abs(b).max()))
    wins = int((d > tol).sum())
    losses = int((d < -tol).sum())
    return wins, int(d.size) - wins - losses, losses
