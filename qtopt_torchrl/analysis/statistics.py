"""Aggregates over seeds from the field's library, and what a family of claims decides.

``rliable`` (Agarwal et al., "Deep Reinforcement Learning at the Edge of the Statistical Precipice", NeurIPS
2021) gives the aggregates beside the paper's min-max bands: the interquartile mean of the seeds (IQM, the 25%
trimmed mean: with three seeds nothing is trimmed and it is their mean), its stratified-bootstrap percentile
interval, the interval of the difference between two curves' IQMs (each curve's seeds resampled independently),
and the probability of improvement P(A > B) (the chance that a seed of A is ahead of a seed of B, ties half; the
Mann-Whitney U over n * m). The bootstrap draws ``BOOTSTRAP_REPS`` resamples from a fixed seed, so a table prints
the same digits every time (the resamples are of positions, so the digits also depend on the seeds' order: a curve
lists its runs by seed, ``group_runs``). Few seeds make these intervals narrow rather than wide: three values have only 10
distinct resamples, and at 95% the interval of a curve's IQM is its seeds' own range (each extreme is a resample's
mean with probability 1/27 > 2.5%); they describe the seeds, they do not widen to what three seeds cannot show.

For a family of claims (``Family``): each claim's exact one-sided Mann-Whitney p-value (``mann_whitney_p``, every
split of the pooled seeds counted), how many decisions chance alone would give, and which decisions survive Holm's
step-down (family-wise error) or Benjamini-Hochberg's step-up (false discovery rate) correction.
"""
from __future__ import annotations

import itertools
import json
import math
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from qtopt_torchrl.analysis.curves import RunCurve, curve_order, seed_aucs
from qtopt_torchrl.errors import ConfigError

BOOTSTRAP_REPS = 2000  # resamples per interval: stable to the printed digit at these sizes, ~0.2 s an interval
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95
_EXACT_SPLITS = 200_000  # up to this many splits of the pooled seeds (10 against 10) the p-value is enumerated


@contextmanager
def _seeded():
    """rliable's bootstrap draws from numpy's global generator (its ``random_state`` does not reach the draws), so
    it is seeded here and the caller's state put back."""
    state = np.random.get_state()
    np.random.seed(BOOTSTRAP_SEED)
    try:
        yield
    finally:
        np.random.set_state(state)


def _scores(values) -> np.ndarray:
    """rliable's layout: runs x tasks (one task here: one env, one measure)."""
    scores = np.asarray(values, dtype=float).reshape(-1, 1)
    if len(scores) == 0 or not np.isfinite(scores).all():
        raise ConfigError("an interval needs finite values from at least one seed (a 'never' has no mean)")
    return scores


def iqm(values) -> float:
    from rliable import metrics

    return float(metrics.aggregate_iqm(_scores(values)))


@dataclass(frozen=True)
class Interval:
    """A point estimate and its ``CONFIDENCE`` stratified-bootstrap percentile interval."""

    point: float
    low: float
    high: float

    def show(self, digits: int = 2, sign: bool = False, fmt=None) -> str:
        if fmt is not None:
            return f"{fmt(self.point)} [{fmt(self.low)}, {fmt(self.high)}]"
        spec = f"{'+' if sign else ''}.{digits}f"
        return f"{self.point:{spec}} [{self.low:{spec}}, {self.high:{spec}}]"


def iqm_interval(values) -> Interval:
    """The IQM of one curve's seed values and its bootstrap interval (rliable's ``get_interval_estimates``)."""
    from rliable import library, metrics

    scores = _scores(values)
    with _seeded():
        point, interval = library.get_interval_estimates(
            {"x": scores}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=BOOTSTRAP_REPS,
            confidence_interval_size=CONFIDENCE)
    return Interval(float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0]))


def difference_interval(values_a, values_b) -> Interval:
    """IQM(A) - IQM(B) and its interval, A's and B's seeds resampled independently (rliable's
    ``StratifiedIndependentBootstrap``, through ``get_interval_estimates`` with the pair of score arrays)."""
    from rliable import library, metrics

    a, b = _scores(values_a), _scores(values_b)
    with _seeded():
        point, interval = library.get_interval_estimates(
            {"d": [a, b]}, lambda x, y: np.array([metrics.aggregate_iqm(x) - metrics.aggregate_iqm(y)]),
            reps=BOOTSTRAP_REPS, confidence_interval_size=CONFIDENCE)
    return Interval(float(point["d"][0]), float(interval["d"][0, 0]), float(interval["d"][1, 0]))


def probability_of_improvement(ahead_a, ahead_b) -> float:
    """P(a seed of A is ahead of a seed of B), ties counting half (rliable's ``probability_of_improvement``); the
    values signed so that higher is ahead (``inf``: ahead of everything)."""
    from rliable import metrics

    a, b = (np.asarray(v, dtype=float).reshape(-1, 1) for v in (ahead_a, ahead_b))
    return float(metrics.probability_of_improvement(a, b))


def _u(a: np.ndarray, b: np.ndarray) -> float:
    return float((a[:, None] > b[None, :]).sum() + 0.5 * (a[:, None] == b[None, :]).sum())


def mann_whitney_p(ahead_a, ahead_b) -> float:
    """The exact one-sided Mann-Whitney p-value that A is ahead of B: the share of the splits of the pooled values
    into groups of A's and B's sizes whose U is at least the observed one (ties conditioned on, as they fell).
    Complete separation of 3 against 3 gives 1/20, of 5 against 5 1/252."""
    a, b = np.asarray(ahead_a, dtype=float), np.asarray(ahead_b, dtype=float)
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError("mann_whitney_p takes one value a seed a side (mann_whitney_p_rows: many sets at once)")
    return float(mann_whitney_p_rows(a[None], b[None])[0])


def mann_whitney_p_rows(ahead_a, ahead_b) -> np.ndarray:
    """``mann_whitney_p`` of each row: ``[D, n]`` and ``[D, m]`` values -> ``[D]`` p-values (the verdicts' redraws of
    the runs' evaluation noise, ``analysis.noise``). Every split of the pooled n + m positions is counted at once:
    ``U`` of a split is ``sum_ij in(i) out(j) C_ij`` over the pairwise comparisons ``C_ij = [x_i > x_j] + [x_i = x_j] / 2``
    of the row's pooled values."""
    a, b = np.atleast_2d(np.asarray(ahead_a, dtype=float)), np.atleast_2d(np.asarray(ahead_b, dtype=float))
    n, m = a.shape[1], b.shape[1]
    if n == 0 or m == 0:
        raise ConfigError("a p-value needs at least one seed a side")
    if math.comb(n + m, n) > _EXACT_SPLITS:
        from scipy.stats import mannwhitneyu

        return np.asarray(mannwhitneyu(a, b, alternative="greater", method="asymptotic", axis=1).pvalue, dtype=float)
    pooled = np.concatenate([a, b], axis=1)  # [D, N]
    with np.errstate(invalid="ignore"):  # (inf - inf: "never" against "never", a tie)
        comparisons = (pooled[:, :, None] > pooled[:, None, :]) + 0.5 * (pooled[:, :, None] == pooled[:, None, :])
    inside = np.zeros((math.comb(n + m, n), n + m))
    for row, chosen in enumerate(itertools.combinations(range(n + m), n)):
        inside[row, list(chosen)] = 1.0
    splits = np.einsum("si,dij,sj->ds", inside, comparisons, 1.0 - inside)  # U of every split, every row
    observed = comparisons[:, :n, n:].sum(axis=(1, 2))  # A's own split: the first n positions
    # (U takes values in halves: a tolerance below the observed one counts it in)
    return (splits >= observed[:, None] - 1e-9).mean(axis=1)


def holm(pvalues, alpha: float) -> list[bool]:
    """Holm's step-down rejections: the k-th smallest p-value (k from 0) is rejected while every one up to it is at
    most alpha / (m - k); the family-wise chance of any false rejection stays at most alpha, whatever the
    dependence between the tests."""
    p = np.asarray(pvalues, dtype=float)
    reject = [False] * len(p)
    for k, i in enumerate(np.argsort(p, kind="stable")):
        if p[i] > alpha / (len(p) - k):
            break
        reject[i] = True
    return reject


def benjamini_hochberg(pvalues, q: float) -> list[bool]:
    """Benjamini-Hochberg's step-up rejections: the k smallest p-values, for the largest k (from 1) whose k-th
    smallest is at most k * q / m; the expected share of false rejections among the rejections stays at most q
    (for independent or positively dependent tests)."""
    p = np.asarray(pvalues, dtype=float)
    order = np.argsort(p, kind="stable")
    passing = [k for k in range(1, len(p) + 1) if p[order[k - 1]] <= k * q / len(p)]
    reject = [False] * len(p)
    for i in order[: max(passing, default=0)]:
        reject[i] = True
    return reject


@dataclass(frozen=True)
class OneSidedTest:
    """One one-sided test a claim makes: ``A > B`` makes two (a confirmation: A ahead; a refutation: A behind),
    ``A ~ B`` one (its refutation). ``chance``: the probability that equal curves decide it (a p-value at the level in
    its direction: ``verdicts.decision_chance``); ``decided``: whether the verdict is this test's; ``inside_noise``: its p-value is at the level
    but the separation does not stand the runs' own evaluation noise (``analysis.noise``), so it decides nothing."""

    figure: str
    claim: str
    direction: str  # "confirmed" or "refuted"
    p: float
    chance: float
    decided: bool
    inside_noise: bool = False


@dataclass
class Family:
    """The tests of a set of claims, each counted once (the latest of a claim judged twice)."""

    tests: list[OneSidedTest]
    alpha: float

    @classmethod
    def read(cls, path: Path, alpha: float) -> Family:
        """The tests ``compare --family FILE`` appended (a JSON object a line), the latest per figure and claim."""
        latest: dict[tuple[str, str, str], OneSidedTest] = {}
        try:
            lines = Path(path).read_text().splitlines()
        except OSError as err:
            raise ConfigError(f"family file {path} cannot be read ({err})") from None
        for line in filter(str.strip, lines):
            test = OneSidedTest(**json.loads(line))
            latest[(test.figure, test.claim, test.direction)] = test
        if not latest:
            raise ConfigError(f"{path} holds no test: write it with 'analysis compare ... --family {path}'")
        return cls(list(latest.values()), alpha)

    @staticmethod
    def append(path: Path, tests: list[OneSidedTest]) -> None:
        with Path(path).open("a") as f:
            for test in tests:
                f.write(json.dumps(asdict(test)) + "\n")

    def summary(self) -> str:
        tests = self.tests
        claims = {(t.figure, t.claim) for t in tests}
        decided = [t for t in tests if t.decided]
        chance = sum(t.chance for t in tests)
        ps = [t.p for t in tests]
        survivors = {name: [t for t, r in zip(tests, rejected) if r and t.decided]
                     for name, rejected in (("Holm", holm(ps, self.alpha)),
                                            ("Benjamini-Hochberg", benjamini_hochberg(ps, self.alpha)))}
        lines = [f"{len(claims)} claims, {len(tests)} one-sided tests at level {self.alpha:g} (a claim 'A > B' makes "
                 f"two: confirmed or refuted; 'A ~ B' one: refuted)",
                 f"decisions: {len(decided)} ({sum(t.direction == 'confirmed' for t in decided)} confirmed, "
                 f"{sum(t.direction == 'refuted' for t in decided)} refuted)",
                 f"expected by chance alone, were no curve different from another: {chance:.2f}",
                 f"at the level but inside the runs' evaluation noise, so undecided: "
                 f"{sum(t.inside_noise for t in tests)}" + "".join(f"\n  {t.figure}: {t.claim} {t.direction} (p = {t.p:.4g})"
                                                              for t in tests if t.inside_noise),
                 f"smallest p-value: {min(ps):.4g}; Holm's threshold for it: {self.alpha / len(tests):.4g}"]
        for name, kept in survivors.items():
            listed = "; ".join(f"{t.figure}: {t.claim} {t.direction} (p = {t.p:.4g})" for t in kept)
            lines.append(f"surviving {name}: {len(kept)}{': ' + listed if kept else ''}")
        return "\n".join(lines)


def scores_table(curves: dict[str, list[RunCurve]], metric: str = "return") -> str:
    """The table's rliable aggregates: each curve's IQM of its seeds' final values and of their AUCs, with their
    bootstrap intervals."""
    digits = 2 if metric == "return" else 4
    name = "return" if metric == "return" else "reward per step"
    lines = [f"| curve | seeds | IQM final {name} [{CONFIDENCE:.0%} CI] | IQM AUC [{CONFIDENCE:.0%} CI] |",
             "| --- | --- | --- | --- |"]
    for label, runs in sorted(curves.items(), key=lambda item: curve_order(item[0])):
        finals = [r.final_value(metric) for r in runs]
        aucs = seed_aucs(runs, metric)
        lines.append(f"| {label} | {len(runs)} | {iqm_interval(finals).show(digits)} | "
                     f"{iqm_interval(aucs).show(digits)} |")
    few = max(len(runs) for runs in curves.values()) <= 3
    lines.append(f"\n(rliable: interquartile mean over seeds, {CONFIDENCE:.0%} stratified-bootstrap percentile "
                 f"interval, {BOOTSTRAP_REPS:,} resamples from seed {BOOTSTRAP_SEED}"
                 f"{'; with three seeds or fewer the IQM is their mean and the interval their range' if few else ''})")
    return "\n".join(lines)
