"""Statistics over seeds and images: mean and spread of a metric over training seeds, and a
paired bootstrap interval of the difference between two methods.

Why a paired, two-level bootstrap: the same test images are scored by every method, so the
per-image difference removes the (large) image-to-image spread of the metric; the training seed
is a second source of variance that an interval over images alone would ignore (on SynthNight
the seed moves a method by more than the spread between methods at a small budget). Each
bootstrap replicate therefore draws

* the test images with replacement, the same draw for both methods (pairing), and
* the seeds with replacement. In the DAG the seed names a whole chain: the night run of seed s
  starts from the day prior of seed s, so seed s of method A and seed s of method B share their
  start, and two methods trained with the same seeds are resampled seed by seed, the same draw
  for both (``paired_seeds``). Methods with different seeds are drawn independently,

and takes ``mean(A over its drawn seeds and images) - mean(B over its drawn seeds and
images)``. The percentile interval of those replicates is reported; a difference whose interval
contains 0 is "not significant". With one seed per method the interval is over images only (and
says so).

Why a second, seed-level interval beside it: with three seeds the bootstrap's seed level is too
narrow. Resampling three values with replacement gives their mean a spread of sqrt(2/3) of its
standard error, and the percentile interval takes normal-like quantiles where a mean of three
values needs Student's t with 2 degrees of freedom (4.30 instead of 1.96 standard errors). For
methods trained with the same seeds, :func:`seed_t_interval` averages each seed's per-image
differences and gives the t interval of the mean of those S seed-level differences: the seed is
the unit of replication and the test images are taken as given (their sampling error shared by
all seeds is not in it, which is the bootstrap's image level). Neither interval holds its 95%
on both counts; docs/findings.md#seeds-and-intervals simulates their coverage on SynthNight's
variances (scripts/seed_interval_coverage.py).

The benchmark's own statistic of a paired difference, the one its targets and null results are
stated in, is the chain statistic at the end of this module (:class:`ChainDifference`,
:func:`chain_comparisons`; docs/benchmark_design.md): the mean over seed chains of each chain's
mean difference, with a standard error from the chains' pooled spread and a bootstrap over the
test sequences, a t interval and the minimum detectable effect. The intervals above stay beside
it in the report for comparison.

Arrays are (S, N): S seeds (rows) by N images (columns, in the same image order for both
methods); values are per-image metrics such as AbsRel (dimensionless, lower is better).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import numpy as np

#: bootstrap replicates and the seed of their generator (fixed: the report is deterministic)
N_BOOTSTRAP = 2000
BOOTSTRAP_SEED = 0


@dataclass(frozen=True)
class SeedSummary:
    """A metric over seeds: ``mean`` and sample ``std`` (ddof 1; 0.0 for one seed) of the
    per-seed values, and the number of seeds ``n``."""

    mean: float
    std: float
    n: int

    def format(self, decimals: int = 3) -> str:
        """``"0.123 ± 0.004"``, or ``"0.123"`` for one seed."""
        if self.n < 2:
            return f"{self.mean:.{decimals}f}"
        return f"{self.mean:.{decimals}f} ± {self.std:.{decimals}f}"


def seed_summary(values: Sequence[float]) -> SeedSummary:
    """Mean and sample standard deviation of one metric over seeds.

    Args:
        values: the metric of each seed (at least one finite value).

    Raises:
        ValueError: no values, or a non-finite one.
    """
    v = np.asarray(list(values), dtype=np.float64)
    if v.size == 0:
        raise ValueError("seed_summary: no values")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"seed_summary: non-finite values {v.tolist()}")
    std = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return SeedSummary(float(v.mean()), std, int(v.size))


@dataclass(frozen=True)
class PairedDifference:
    """``mean(A) - mean(B)`` over seeds and images with a bootstrap percentile interval.

    ``significant`` is True when the interval excludes 0. ``seeds_a``, ``seeds_b``,
    ``images`` and ``paired_seeds`` record what the interval is over."""

    difference: float
    low: float
    high: float
    level: float
    seeds_a: int
    seeds_b: int
    images: int
    #: ``(sequence, mean(A) - mean(B) over that sequence's images and all seeds)``, in the
    #: images' order, when the images are known by ``"<seq>/<frame>"`` keys
    #: (:func:`compare_methods`); empty otherwise
    sequences: tuple[tuple[str, float], ...] = ()
    #: the seeds were resampled in pairs (both methods ran the same seeds)
    paired_seeds: bool = False
    #: :func:`seed_t_interval` of the same difference (paired seeds, two or more), else None
    seed_t: tuple[float, float] | None = None

    @property
    def significant(self) -> bool:
        return _excludes_zero(self.low, self.high)

    def format(self, decimals: int = 3) -> str:
        """``"+0.012 [+0.004, +0.020]"`` followed by ``" not significant"`` when the interval
        contains 0."""
        return f"{self.difference:+.{decimals}f} " + _interval_text(self.low, self.high, decimals)

    def format_seed_t(self, decimals: int = 3) -> str:
        """``"[-0.034, +0.035] not significant"`` (the seed-level t interval, marked like
        :meth:`format`), or ``"-"`` when there is none (one seed, or unpaired seeds)."""
        if self.seed_t is None:
            return "-"
        return _interval_text(*self.seed_t, decimals)

    def format_sequences(self, decimals: int = 3) -> str:
        """``"A lower in 3 of 4: -0.021, -0.010, +0.004, -0.015"`` (the per-sequence
        differences), or ``"-"`` when they are not known."""
        if not self.sequences:
            return "-"
        lower = sum(d < 0 for _, d in self.sequences)
        values = ", ".join(f"{d:+.{decimals}f}" for _, d in self.sequences)
        return f"A lower in {lower} of {len(self.sequences)}: {values}"


def _excludes_zero(low: float, high: float) -> bool:
    return low > 0.0 or high < 0.0


def _interval_text(low: float, high: float, decimals: int) -> str:
    """``"[-0.010, +0.020] not significant"``: an interval, marked when it contains 0."""
    text = f"[{low:+.{decimals}f}, {high:+.{decimals}f}]"
    return text if _excludes_zero(low, high) else text + " not significant"


def _as_seed_image_matrix(values, name: str, caller: str = "paired_bootstrap") -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{caller}: {name} must be (seeds, images), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{caller}: {name} has non-finite values")
    return a


def paired_bootstrap(a, b, *, level: float = 0.95, n_boot: int = N_BOOTSTRAP,
                     seed: int = BOOTSTRAP_SEED, paired_seeds: bool = False) -> PairedDifference:
    """Paired two-level bootstrap of ``mean(a) - mean(b)`` (see the module docstring).

    Args:
        a, b: (S_a, N) and (S_b, N) per-image values of methods A and B, the N columns being
            the same images in the same order; a 1-D (N,) array counts as one seed.
        level: coverage of the percentile interval, in (0, 1).
        n_boot: bootstrap replicates (>= 100).
        seed: seed of the resampling generator.
        paired_seeds: row k of ``a`` and row k of ``b`` come from the same seed (the same day
            prior): draw one set of seed rows for both. Needs S_a == S_b.

    Returns:
        the observed difference (mean over all seeds and images of A minus that of B) and its
        interval.

    Raises:
        ValueError: shapes that do not pair (different N, or different S with
            ``paired_seeds``), a non-finite value, a bad level.
    """
    a = _as_seed_image_matrix(a, "a")
    b = _as_seed_image_matrix(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"paired_bootstrap: a has {a.shape[1]} images and b {b.shape[1]}: they must be the same images")
    if paired_seeds and a.shape[0] != b.shape[0]:
        raise ValueError(f"paired_bootstrap: paired_seeds needs as many seeds in a ({a.shape[0]}) as in b ({b.shape[0]})")
    if not 0.0 < level < 1.0:
        raise ValueError(f"paired_bootstrap: level must be in (0, 1), got {level}")
    if n_boot < 100:
        raise ValueError(f"paired_bootstrap: n_boot must be >= 100, got {n_boot}")
    rng = np.random.default_rng(seed)
    n = a.shape[1]
    diffs = np.empty(n_boot)
    for r in range(n_boot):
        images = rng.integers(0, n, n)
        sa = rng.integers(0, a.shape[0], a.shape[0])
        sb = sa if paired_seeds else rng.integers(0, b.shape[0], b.shape[0])
        diffs[r] = a[np.ix_(sa, images)].mean() - b[np.ix_(sb, images)].mean()
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(diffs, [tail, 1.0 - tail])
    return PairedDifference(float(a.mean() - b.mean()), float(low), float(high), level,
                            a.shape[0], b.shape[0], n, paired_seeds=paired_seeds)


def seed_t_interval(a, b, *, level: float = 0.95) -> tuple[float, float]:
    """Student-t interval of ``mean(a) - mean(b)`` over paired seeds.

    Each seed's difference is the mean over images of its per-image differences, d_s =
    mean_i(a[s, i] - b[s, i]); the interval is mean(d) +- t_{(1 + level) / 2, S - 1} *
    std(d, ddof 1) / sqrt(S). Its centre equals :func:`paired_bootstrap`'s observed difference.

    Args:
        a, b: (S, N) per-image values of methods A and B, row k of both from the same seed,
            columns the same images; S >= 2.
        level: coverage, in (0, 1).

    Returns:
        (low, high), in the metric's units.

    Raises:
        ValueError: shapes that do not pair, fewer than two seeds, a non-finite value, a bad level.
    """
    a = _as_seed_image_matrix(a, "a", "seed_t_interval")
    b = _as_seed_image_matrix(b, "b", "seed_t_interval")
    if a.shape != b.shape:
        raise ValueError(f"seed_t_interval: a {a.shape} and b {b.shape} must be the same seeds and images")
    if a.shape[0] < 2:
        raise ValueError(f"seed_t_interval: needs two or more paired seeds, got {a.shape[0]}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"seed_t_interval: level must be in (0, 1), got {level}")
    # imported here: scipy.stats takes 0.8 s to import, and most processes that import this
    # module never call this function (every scoring stage: stages/dag/evaluate.py imports
    # seed_summary)
    from scipy import stats

    d = (a - b).mean(axis=1)
    half = float(stats.t.ppf((1.0 + level) / 2.0, d.size - 1)) * float(d.std(ddof=1)) / np.sqrt(d.size)
    return float(d.mean() - half), float(d.mean() + half)


def align_images(per_image: Mapping[str, Mapping[str, float]], keys: Sequence[str] | None = None
                 ) -> tuple[list[str], np.ndarray]:
    """Per-image values of several seeds on their common images, in one order.

    Args:
        per_image: seed name -> {image key -> value}.
        keys: the image order to use (default: the sorted keys every seed has).

    Returns:
        (image keys, (S, N) array in ``per_image``'s seed order).

    Raises:
        ValueError: no seed, or no image common to all seeds, or a requested key missing.
    """
    if not per_image:
        raise ValueError("align_images: no seeds")
    common = set.intersection(*(set(v) for v in per_image.values()))
    if keys is None:
        keys = sorted(common)
    missing = [k for k in keys if k not in common]
    if missing:
        raise ValueError(f"align_images: images {missing[:3]} are not scored for every seed")
    if not keys:
        raise ValueError("align_images: the seeds share no scored image")
    return list(keys), np.array([[float(v[k]) for k in keys] for v in per_image.values()])


def gap_closed(method: float, floor: float, ceiling: float) -> float | None:
    """Share of the gap from ``floor`` (e.g. Monodepth2 on raw night frames) to ``ceiling``
    (the day model on the matched day views) that ``method`` closes, for a lower-is-better
    metric: 0 at the floor, 1 at the ceiling, negative when worse than the floor. None when
    the floor is not above the ceiling (no gap to close)."""
    gap = floor - ceiling
    if not gap > 0:
        return None
    return (floor - method) / gap


def per_image_values(rows: Sequence[Mapping], metric: str = "abs_rel") -> dict[str, float]:
    """``{"<seq>/<frame>": value}`` from the per-image rows of one run (the ``per_image.json``
    lists written by the score stage: dicts with "seq", "frame" and the metrics).

    ``metric`` may name a region's metric, ``"regions.<region>.<metric>"`` (region: normal,
    under or over, the exposure regions of stages/imaging.py); an image in which that region
    has no valid GT pixel has no entry for it and is left out."""
    parts = metric.split(".")
    region, key = (parts[1], parts[2]) if len(parts) == 3 and parts[0] == "regions" else (None, metric)
    out = {}
    for row in rows:
        if region is not None and region not in row.get("regions", {}):
            continue
        values = row["regions"][region] if region is not None else row
        if key not in values:
            raise KeyError(f"per-image row of {row.get('seq')}/{row.get('frame')} has no {metric!r}")
        out[f"{row['seq']}/{row['frame']}"] = float(values[key])
    return out


def compare_methods(runs: Mapping[str, Mapping[str, Mapping[str, float]]], pairs: Sequence[tuple[str, str]],
                    **bootstrap) -> list[tuple[str, str, PairedDifference]]:
    """Paired bootstrap for each (A, B) in ``pairs`` whose two methods are both in ``runs``.

    Args:
        runs: method -> seed name -> {image key -> per-image value} (:func:`per_image_values`).
        pairs: (A, B) method pairs; the difference is A - B.
        bootstrap: passed to :func:`paired_bootstrap`.

    Returns:
        (A, B, difference) for every pair present, on the images all seeds of both share;
        the seeds are paired when A and B ran the same seed names (one chain per seed), and
        then the difference also carries :func:`seed_t_interval` (``seed_t``).
    """
    out = []
    for a, b in pairs:
        if a not in runs or b not in runs:
            continue
        keys, ma, mb, paired = seed_image_matrices(runs[a], runs[b])
        found = paired_bootstrap(ma, mb, paired_seeds=paired, **bootstrap)
        seed_t = seed_t_interval(ma, mb, level=found.level) if paired else None
        out.append((a, b, replace(found, sequences=sequence_differences(ma, mb, keys), seed_t=seed_t)))
    return out


def seed_image_matrices(a: Mapping[str, Mapping[str, float]], b: Mapping[str, Mapping[str, float]]
                        ) -> tuple[list[str], np.ndarray, np.ndarray, bool]:
    """Two methods' per-image values on the images every seed of both scored.

    Args:
        a, b: seed name -> {image key -> value} of methods A and B (:func:`per_image_values`).

    Returns:
        (image keys, (S_a, N) values of A, (S_b, N) values of B, paired): ``paired`` when both
        ran the same two or more seed names, and then B's rows are in A's seed order.
    """
    keys, _ = align_images({**{f"a{k}": v for k, v in a.items()}, **{f"b{k}": v for k, v in b.items()}})
    paired = len(a) > 1 and set(a) == set(b)
    _, ma = align_images(a, keys)
    _, mb = align_images({k: b[k] for k in a} if paired else b, keys)
    return keys, ma, mb, paired


def sequence_differences(a: np.ndarray, b: np.ndarray, keys: Sequence[str]) -> tuple[tuple[str, float], ...]:
    """``mean(A) - mean(B)`` per sequence, over its images and all seeds of each method.

    The frames of a sequence are consecutive views of one scene, so they are not independent
    samples: an interval over images can exclude 0 for a difference that only one scene
    carries. The per-sequence differences show whether it holds scene by scene.

    Args:
        a, b: (S_a, N) and (S_b, N) per-image values, columns in ``keys`` order.
        keys: N image keys ``"<seq>/<frame>"``.

    Returns:
        ``(sequence, difference)`` in the order the sequences first appear in ``keys``.
    """
    seqs = [k.split("/", 1)[0] for k in keys]
    out = []
    for seq in dict.fromkeys(seqs):
        cols = [i for i, q in enumerate(seqs) if q == seq]
        out.append((seq, float(a[:, cols].mean() - b[:, cols].mean())))
    return tuple(out)


# ----------------------------------------------------------------------------- the chain statistic
#
# The fixed statistic of a paired difference (docs/benchmark_design.md): the unit is the seed
# chain. For a pair (A, B) and chain s, d_s = mean over the test images of A - B; the estimate is
# the mean of d_s over the n chains, with
#
#     SE^2 = sigma^2 / n + tau^2 / n_seq,
#
# sigma the sample SD of d_s over chains (pooled over every pair of the run and the A/A rows for
# the interval and the MDE, with nu = sum of (n_k - 1) degrees of freedom), tau the spread of the
# difference from sequence to sequence (a bootstrap over the test sequences, whose frames are not
# independent), n_seq the number of test sequences. The 95% interval is mean +- t_{0.975,nu} SE
# and the minimum detectable effect at 80% power MDE = (t_{0.975,nu} + t_{0.80,nu}) SE.

#: fewest degrees of freedom of the pooled sigma for an MDE to show that a target is met
TARGET_MIN_NU = 10
#: power of the minimum detectable effect
MDE_POWER = 0.80
#: the A/A arm of variant ``v`` is the variant ``v + AA_SUFFIX`` (the same recipe, one random
#: stream drawn anew: stages/training/streams.py)
AA_SUFFIX = "_aa"


def t_quantile(p: float, nu: int) -> float:
    """Student's t quantile ``t_{p,nu}`` (p in (0, 1), nu >= 1 degrees of freedom)."""
    if not 0.0 < p < 1.0 or nu < 1:
        raise ValueError(f"t_quantile: needs 0 < p < 1 and nu >= 1, got p={p}, nu={nu}")
    from scipy import stats  # 0.8 s to import: only where a quantile is needed

    return float(stats.t.ppf(p, nu))


def chain_differences(a, b) -> np.ndarray:
    """d_s = mean over images of ``a[s] - b[s]``: (S,) from two (S, N) arrays of the same chains
    (rows) and images (columns)."""
    a = _as_seed_image_matrix(a, "a", "chain_differences")
    b = _as_seed_image_matrix(b, "b", "chain_differences")
    if a.shape != b.shape:
        raise ValueError(f"chain_differences: a {a.shape} and b {b.shape} must be the same chains and images")
    return (a - b).mean(axis=1)


def sequence_tau(a, b, keys: Sequence[str], *, n_boot: int = N_BOOTSTRAP, seed: int = BOOTSTRAP_SEED
                 ) -> tuple[float, int]:
    """The sequence part of the standard error, as ``(tau, n_seq)`` with tau^2 / n_seq the
    variance of the mean difference when the test sequences are drawn anew.

    The per-image differences are averaged over the chains; each bootstrap replicate draws
    ``n_seq`` sequences with replacement (a sequence keeps all its frames) and takes the mean
    difference over the frames drawn. tau = sqrt(n_seq * variance of the replicates, ddof 1).
    With sequences of equal length tau tends to the SD (ddof 0) of the per-sequence mean
    differences. One sequence gives tau = 0 (no spread can be seen).

    Args:
        a, b: (S, N) per-image values, the same chains and images; keys: the N image keys
            ``"<seq>/<frame>"``.
        n_boot, seed: replicates (>= 100) and the seed of their generator (fixed: the metrics
            are deterministic).
    """
    a = _as_seed_image_matrix(a, "a", "sequence_tau")
    b = _as_seed_image_matrix(b, "b", "sequence_tau")
    if a.shape[1] != b.shape[1] or len(keys) != a.shape[1]:
        raise ValueError(f"sequence_tau: a has {a.shape[1]} images, b {b.shape[1]}, keys {len(keys)}")
    if n_boot < 100:
        raise ValueError(f"sequence_tau: n_boot must be >= 100, got {n_boot}")
    per_image = a.mean(axis=0) - b.mean(axis=0)
    seqs = [k.split("/", 1)[0] for k in keys]
    names = list(dict.fromkeys(seqs))
    index = {s: i for i, s in enumerate(names)}
    codes = np.array([index[s] for s in seqs])
    sums = np.bincount(codes, weights=per_image, minlength=len(names))
    counts = np.bincount(codes, minlength=len(names)).astype(np.float64)
    n_seq = len(names)
    if n_seq < 2:
        return 0.0, n_seq
    draws = np.random.default_rng(seed).integers(0, n_seq, (n_boot, n_seq))
    means = sums[draws].sum(axis=1) / counts[draws].sum(axis=1)
    return float(np.sqrt(n_seq * means.var(ddof=1))), n_seq


def pooled_sigma(spreads: Sequence[tuple[float, int]]) -> tuple[float | None, int]:
    """The pooled SD of d_s and its degrees of freedom from ``(sigma_k, n_k)`` of several pairs:
    nu = sum(n_k - 1), sigma^2 = sum((n_k - 1) sigma_k^2) / nu. Pairs with one chain add
    nothing; (None, 0) when no pair has two chains."""
    nu = sum(n - 1 for _, n in spreads if n >= 2)
    if nu == 0:
        return None, 0
    return float(np.sqrt(sum((n - 1) * s * s for s, n in spreads if n >= 2) / nu)), int(nu)


def shows_target(nu: int) -> bool:
    """Whether an MDE from a sigma with ``nu`` degrees of freedom can show that a target is met
    (nu >= :data:`TARGET_MIN_NU`: one pair's sigma from three chains, nu = 2, cannot)."""
    return nu >= TARGET_MIN_NU


def minimum_detectable_effect(se: float, nu: int, level: float = 0.95, power: float = MDE_POWER) -> float:
    """``(t_{(1+level)/2,nu} + t_{power,nu}) * se``: the smallest true difference the two-sided
    test at ``level`` detects with probability ``power`` (metric units, like ``se``)."""
    return (t_quantile((1.0 + level) / 2.0, nu) + t_quantile(power, nu)) * se


def chain_se(sigma: float, n: int, tau: float, n_seq: int) -> float:
    """sqrt(sigma^2 / n + tau^2 / n_seq): the standard error of a mean over ``n`` chains on
    ``n_seq`` test sequences."""
    return float(np.sqrt(sigma * sigma / n + tau * tau / max(n_seq, 1)))


@dataclass(frozen=True)
class ChainDifference:
    """One pair's chain statistic: ``mean`` of d_s over ``n`` chains, the pair's own ``sigma``
    (SD of d_s, ddof 1; None with one chain), ``tau`` and ``n_seq`` (:func:`sequence_tau`),
    ``images``; with the pooled sigma and its ``nu`` (:meth:`with_pooled`) the interval
    ``lo``/``hi`` and the ``mde``, all in the metric's units. Negative = A lower."""

    a: str
    b: str
    mean: float
    sigma: float | None
    n: int
    tau: float
    n_seq: int
    images: int
    sigma_pooled: float | None = None
    nu: int = 0
    level: float = 0.95

    @property
    def name(self) -> str:
        return f"{self.a}-{self.b}"

    @property
    def is_aa(self) -> bool:
        """The A/A row of a variant (its mean enters no decision, its spread is pooled)."""
        return self.b == self.a + AA_SUFFIX

    def with_pooled(self, sigma: float | None, nu: int) -> "ChainDifference":
        return replace(self, sigma_pooled=sigma, nu=int(nu))

    @property
    def se(self) -> float | None:
        if self.sigma_pooled is None or self.nu < 1:
            return None
        return chain_se(self.sigma_pooled, self.n, self.tau, self.n_seq)

    @property
    def interval(self) -> tuple[float, float] | None:
        se = self.se
        if se is None:
            return None
        half = t_quantile((1.0 + self.level) / 2.0, self.nu) * se
        return self.mean - half, self.mean + half

    @property
    def mde(self) -> float | None:
        se = self.se
        return None if se is None else minimum_detectable_effect(se, self.nu, self.level)

    @property
    def detected(self) -> bool:
        """The interval excludes 0."""
        found = self.interval
        return found is not None and _excludes_zero(*found)

    def record(self, decimals: int = 5) -> dict:
        """The ``differences`` entry of the metrics files: mean, lo, hi, mde, nu (of the pooled
        sigma), sigma (the pair's own), sigma_pooled, tau, n (chains), n_seq, images and
        shows_target (nu >= :data:`TARGET_MIN_NU`)."""
        def r(x):
            return None if x is None else round(float(x), decimals)

        lo, hi = self.interval or (None, None)
        return {"mean": r(self.mean), "lo": r(lo), "hi": r(hi), "mde": r(self.mde), "nu": self.nu,
                "sigma": r(self.sigma), "sigma_pooled": r(self.sigma_pooled), "tau": r(self.tau), "n": self.n,
                "n_seq": self.n_seq, "images": self.images, "shows_target": shows_target(self.nu)}

    def format(self, decimals: int = 3) -> str:
        """``"+0.060 [+0.046, +0.075]"`` when the interval excludes 0, else ``"+0.004, no effect
        larger than 0.026"``: a null result is worded by its MDE, never as "no effect"."""
        found = self.interval
        if found is None:
            return f"{self.mean:+.{decimals}f} (one chain: no interval)"
        if self.detected:
            return f"{self.mean:+.{decimals}f} [{found[0]:+.{decimals}f}, {found[1]:+.{decimals}f}]"
        return (f"{self.mean:+.{decimals}f} [{found[0]:+.{decimals}f}, {found[1]:+.{decimals}f}], "
                f"no effect larger than {self.mde:.{decimals}f}")

    def format_mde(self, decimals: int = 3) -> str:
        """``"0.026 (nu 22)"``, marked ``" cannot show a target"`` when nu < :data:`TARGET_MIN_NU`."""
        if self.mde is None:
            return "-"
        text = f"{self.mde:.{decimals}f} (nu {self.nu})"
        return text if shows_target(self.nu) else text + ", cannot show a target"


def chain_difference(a: Mapping[str, Mapping[str, float]], b: Mapping[str, Mapping[str, float]],
                     names: tuple[str, str] = ("a", "b"), **tau) -> ChainDifference | None:
    """The chain statistic of A - B (without the pooled sigma) on the chains (seed names) both
    ran and the images every one of those chains scored; None when they share no chain.

    Args:
        a, b: seed name -> {image key ``"<seq>/<frame>"`` -> value} (:func:`per_image_values`).
        names: (A, B) method names, kept in the result.
        tau: passed to :func:`sequence_tau`.
    """
    chains = [s for s in a if s in b]
    if not chains:
        return None
    keys, _ = align_images({**{f"a{s}": a[s] for s in chains}, **{f"b{s}": b[s] for s in chains}})
    _, ma = align_images({s: a[s] for s in chains}, keys)
    _, mb = align_images({s: b[s] for s in chains}, keys)
    d = chain_differences(ma, mb)
    spread, n_seq = sequence_tau(ma, mb, keys, **tau)
    return ChainDifference(names[0], names[1], float(d.mean()), float(d.std(ddof=1)) if d.size > 1 else None,
                           int(d.size), spread, n_seq, len(keys))


def with_aa_pairs(pairs: Sequence[tuple[str, str]], variants: Sequence[str]) -> list[tuple[str, str]]:
    """``pairs`` followed by the A/A row ``(v, v_aa)`` of every ``v_aa`` among ``variants``
    whose ``v`` is there too (once each)."""
    out = [tuple(p) for p in pairs]
    for name in variants:
        base = name[: -len(AA_SUFFIX)] if name.endswith(AA_SUFFIX) else None
        if base and base in variants and (base, name) not in out:
            out.append((base, name))
    return out


def chain_comparisons(runs: Mapping[str, Mapping[str, Mapping[str, float]]], pairs: Sequence[tuple[str, str]],
                      pooled: tuple[float | None, int] | None = None, **tau) -> dict[str, ChainDifference]:
    """The chain statistic of every pair of ``pairs`` (and the A/A rows of ``runs``,
    :func:`with_aa_pairs`) whose two methods are in ``runs``, keyed ``"<a>-<b>"``, each with the
    sigma pooled over all of them (:func:`pooled_sigma`), or with ``pooled`` = (sigma, nu) when
    given (the run's pooled sigma, computed over its full set of pairs by the evaluate stage).

    Args:
        runs: method -> seed name -> {image key -> value} (:func:`seeded_values`).
        pairs: (A, B) method pairs, the difference being A - B.
    """
    found = {}
    for a, b in with_aa_pairs(pairs, list(runs)):
        if a in runs and b in runs and f"{a}-{b}" not in found:
            d = chain_difference(runs[a], runs[b], (a, b), **tau)
            if d is not None:
                found[d.name] = d
    if pooled is None:
        pooled = pooled_sigma([(d.sigma, d.n) for d in found.values() if d.sigma is not None])
    return {k: d.with_pooled(*pooled) for k, d in found.items()}


def seeded_values(per_image: Mapping[str, Mapping], split: str, gt_kind: str, key: str = "abs_rel"
                  ) -> dict[str, dict[str, dict[str, float]]]:
    """variant -> seed -> {image -> ``key``} from the evaluate stage's ``per_image/<variant>.json``
    files ({"seeds": {seed: per-image file}}); rows without seeds (day, sanity) are left out."""
    runs = {}
    for name, data in per_image.items():
        seeds = data.get("seeds")
        if not isinstance(seeds, Mapping):
            continue
        vals = {}
        for seed, run in seeds.items():
            values = per_image_values((run.get(split) or {}).get(gt_kind) or [], key)
            if values:  # empty: no image of the split (or, for a region's key, none with that region)
                vals[seed] = values
        if vals:
            runs[name] = vals
    return runs
