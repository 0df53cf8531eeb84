"""The figures the cell and its benchmarks report, each defined once.

Every function returns ``None`` where the figure has nothing to measure (no attempt, no object, no time): a
figure that does not exist, shown as ``n/a`` (:func:`percent`), never as a 0 % that means nothing. Rates are
fractions in [0, 1]; times in s.

Used by ``python -m cell.run`` (the run summary and the console), ``python -m cell.measure``,
``python -m sim_backend.bench`` and its failure diagnosis, the post-mortem and the planner latency command.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

#: How a figure that cannot be measured is shown.
NA = "n/a"
#: The percentiles of every timing figure.
TIMING_PERCENTILES = (50, 95)
#: Confidence level of the intervals the benchmark reports with its rates.
CONFIDENCE = 0.95
#: Resamples of the rounds for a rate's bootstrap interval.
BOOTSTRAP_RESAMPLES = 2000


def success_rate(successes: int, attempts: int) -> float | None:
    """Successful attempts / attempts; None without attempts.

    A success is an attempt whose object was held after the lift and still held over the place bin (the run
    summary: a cycle that delivered its object; the benchmark: an attempt whose cycle ended picked). A failed
    attempt retried within its cycle counts as an attempt, so it lowers the rate even when the cycle ends picked.
    """
    return successes / attempts if attempts else None


def collision_free_rate(collisions: Iterable[bool | None]) -> float | None:
    """Attempts whose gripper and arm touched neither the bin nor another object before the gripper closed /
    attempts whose contacts were checked; None when no attempt was checked.

    ``collisions`` holds one flag per attempt: True (touched something), False (touched nothing) or None (not
    checked). None is left out of both counts: a real cell checks no contacts, and in sim an attempt that
    stopped before its contacts were judged (the arm did not reach its approach pose, a plan that was never
    executed) carries no flag. A collision during lift or transport does not count against the rate. In sim a
    touch is a contact the physics pushed on; a pass within the simulator's contact margin (about 1 mm) is a
    near miss, not a collision (``AttemptDiagnostics.near_before_close``).
    """
    known = [c for c in collisions if c is not None]
    return sum(not c for c in known) / len(known) if known else None


def completion(removed: int, placed: int | None) -> float | None:
    """Objects removed from the bin / objects placed in it at the start; None without objects.

    The benchmark counts removed as the objects the simulator found delivered to the place bin
    (``SimOracle.objects_placed``: in it or falling into it, and touching neither the gripper nor the arm, so a
    part caught on a finger after the release is not delivered). The run summary counts its picked cycles (each
    confirmed by the simulator's place bin in sim), so an object that fell out of the bin some other way is not
    removed for either.
    """
    return removed / placed if placed else None


def first_grasp_success(firsts: Sequence[bool]) -> float | None:
    """Success of each round's first attempt: rounds whose first attempt succeeded / rounds with an attempt
    (the paper's Fig. 7, left); None without rounds."""
    return float(np.mean(firsts)) if len(firsts) else None


def wilson_interval(hits: float, n: float, confidence: float = CONFIDENCE) -> tuple[float, float] | None:
    """Wilson's score interval of the rate ``hits / n`` at ``confidence``, for ``n`` outcomes independent of one
    another (``n`` may be an effective count, not a whole number: :func:`rate_interval`); None when ``n`` is 0."""
    from scipy.stats import norm

    if n <= 0:
        return None
    p, z = hits / n, float(norm.ppf(0.5 + confidence / 2))
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def rate_interval(hits: Sequence[float], totals: Sequence[float], rng: np.random.Generator,
                  confidence: float = CONFIDENCE, resamples: int = BOOTSTRAP_RESAMPLES) -> tuple[float, float] | None:
    """An interval for the rate ``sum(hits) / sum(totals)`` of figures counted per round (successes of a round's
    attempts, objects it removed of those placed), at ``confidence``; None when nothing was counted.

    The attempts and objects of one round are not independent: a round that ends with no grasp found leaves
    several objects at once, and a hard scene makes every attempt in it harder. So the rate's variance is measured
    by resampling the rounds with replacement (a bootstrap, draws from ``rng``), and Wilson's interval
    (:func:`wilson_interval`) is taken with the pooled count divided by how much larger that variance is than
    independent outcomes would give (the design effect, at least 1). Wilson's form keeps the interval inside
    [0, 1] and not a point at a rate of 100 %.
    """
    h, t = np.asarray(hits, dtype=float), np.asarray(totals, dtype=float)
    keep = t > 0
    h, t = h[keep], t[keep]
    if not len(t):
        return None
    n, p = float(t.sum()), float(h.sum() / t.sum())
    effect = 1.0
    if len(t) > 1 and 0.0 < p < 1.0:
        pick = rng.integers(0, len(t), size=(resamples, len(t)))
        variance = float(np.var(h[pick].sum(axis=1) / t[pick].sum(axis=1)))
        effect = max(1.0, variance / (p * (1 - p) / n))
    return wilson_interval(p * n / effect, n / effect, confidence)


def interval_text(interval: tuple[float, float] | None, decimals: int = 1) -> str:
    """An interval as ``96.8–98.6 %``, :data:`NA` for None."""
    if interval is None:
        return NA
    return f"{100 * interval[0]:.{decimals}f}–{100 * interval[1]:.{decimals}f} %"


def picks_per_hour(picks: int, seconds: float) -> float | None:
    """Successful picks per hour of ``seconds`` (wall or simulated time); None when no time passed."""
    return picks / seconds * 3600 if seconds > 0 else None


def mean(values: Sequence[float]) -> float | None:
    """The arithmetic mean (of cycle times, s); None without values."""
    return float(np.mean(values)) if len(values) else None


def percentile(values: Sequence[float], q: float) -> float | None:
    """The ``q``-th percentile of ``values`` (numpy's linear interpolation between the closest ranks: the p50 of
    an even count is the mean of the middle two); None without values."""
    return float(np.percentile(values, q)) if len(values) else None


def percentiles(values: Sequence[float]) -> dict[str, float | None]:
    """``{"p50": ..., "p95": ...}`` of a timing (:func:`percentile`); both None without values."""
    return {f"p{q}": percentile(values, q) for q in TIMING_PERCENTILES}


def percent(value: float | None, decimals: int = 1, sep: str = "") -> str:
    """A rate as a percentage (``0.875`` -> ``87.5%``; ``sep`` goes before the % sign), :data:`NA` for None."""
    return NA if value is None else f"{100 * value:.{decimals}f}{sep}%"
