"""A paper's finding, decided by the seeds: "confirmed", "refuted", "not distinguishable", or for a claim of
equality "not refuted" or "equivalent within m".

A claim compares two curves of a figure on one measure, each seed counted once:

- ``A > B final``: A's final evaluation is higher. ``auc`` instead of ``final``: the area under the
  evaluation curve (its mean over training, the table's "AUC"), the paper's "learning efficiency".
  Confirmed when A's seeds are ahead of B's at the level (below), refuted when they are behind, not
  distinguishable otherwise.
- ``A ~ B final``: A is about as good as B (or better). Refuted when A's seeds are behind B's at the level;
  otherwise "not refuted", which is the absence of a refutation, not evidence of equality. Evidence of
  equality needs a margin, stated in the claim: ``A ~ B final within 1.0`` is "equivalent within 1" when the
  interval of the difference (``statistics.difference_interval``: IQM(A) - IQM(B), 95% bootstrap) lies inside
  (-1, +1), in the measure's units (frames for ``reach``/``rise``). Both need seeds enough for the refutation to
  be a decision (below). (A claim that A is better by more than the margin is ``A > B``, not ``~``.)
- The other measures, for the paper's claims about the shape of a curve (fewer, or less, is ahead):
  ``reach=V``, the frame at which a seed's smoothed curve (the plots' Savitzky-Golay filter) first reaches V
  ("starts the climb earlier": ``reach=0``; a seed that never does is behind every seed that does);
  ``rise=V0:V1``, its frames from its first V0 to its first V1 ("a steeper climb"); ``steady@F``, its mean
  change between consecutive (unsmoothed) evaluations from frame F on ("adds instability").
- ``A - B > C - D auc``: each seed's gain of A over B (the same seed's two runs, on the measure, ahead being
  positive) against each seed's gain of C over D ("PER helps Q2R-Opt more than QT-Opt"). Pairing by seed
  takes out what a seed does to both runs, which the four curves' own ranges carry.

The level: the exact one-sided Mann-Whitney p-value of A's seeds against B's (``statistics.mann_whitney_p``) is at
most ``ALPHA`` = 0.05 in the verdict's direction. With three seeds a side only a complete separation gets there (one
of the 20 ways to split six values into two threes: p = 1/20); with five a side a complete separation has p = 1/252,
and up to four crossings of a seed of B above a seed of A still decide (12/252 = 0.048). "Not distinguishable" is no
decision, not evidence of equality. With fewer seeds even a complete separation is likelier by chance
(1 / C(n + m, n): 0.1 for 2 against 3, 0.5 for one seed a side, as in the paper's Fig. 2), so it decides nothing: the
verdict stays "not distinguishable" and says that the seeds are too few. That holds for ``~`` too: where no
refutation is possible, no equivalence is.

Above the noise: a separation at the level decides only where it also stands the runs' own evaluation noise, in at
least 95% of redraws of every run's evaluations from their standard errors (``analysis.noise``: the final's 100
episodes, each curve point's 10); otherwise the verdict is "not distinguishable" (or "not refuted") and says the
separation lies inside the noise. Each verdict also prints the interval of the difference, the probability of
improvement and the exact one-sided Mann-Whitney p-values (``statistics``), and ``Judgement.tests`` gives its
one-sided tests to a ``Family``, which says what a set of claims decides beyond chance (Holm, Benjamini-Hochberg).
"""
from __future__ import annotations

import functools
import itertools
import math
import re
from dataclasses import dataclass

import numpy as np

from qtopt_torchrl.analysis import noise
from qtopt_torchrl.analysis.curves import RunCurve, aggregate, frames_text, frames_to_threshold, seed_aucs
from qtopt_torchrl.analysis.statistics import (
    CONFIDENCE,
    Interval,
    OneSidedTest,
    difference_interval,
    mann_whitney_p,
    mann_whitney_p_rows,
    probability_of_improvement,
)
from qtopt_torchrl.errors import ConfigError

ALPHA = 0.05  # the level of a decision: the largest one-sided Mann-Whitney p-value (a chance separation) that decides
_MEASURE = r"final|auc|(?:reach|rise)=\S*|steady@\S*"
_CLAIM = re.compile(rf"^\s*(?P<a>.+?)\s+(?P<op>[>~])\s+(?P<b>.+?)(?:\s+(?P<measure>{_MEASURE}))?"
                    r"(?:\s+within\s+(?P<margin>\S+))?\s*$")
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?"
MEASURES = "final, auc, reach=V, rise=V0:V1, steady@FRAMES"


@dataclass(frozen=True)
class Measure:
    """One value per seed and which way is ahead: ``final``, ``auc``, ``reach=V``, ``rise=V0:V1``, ``steady@F``."""

    text: str  # as the claim spells it
    name: str
    args: tuple[float, ...] = ()

    @classmethod
    def parse(cls, text: str) -> Measure:
        forms = {"final": r"final", "auc": r"auc", "reach": rf"reach=({_NUMBER})",
                 "rise": rf"rise=({_NUMBER}):({_NUMBER})", "steady": rf"steady@(\d+)"}
        for name, form in forms.items():
            match = re.fullmatch(form, text)
            if match and not (name == "rise" and float(match[2]) <= float(match[1])):  # (a rise goes up)
                return cls(text, name, tuple(float(g) for g in match.groups()))
        raise ConfigError(f"measure {text!r} is not one of {MEASURES} (e.g. reach=0, rise=0:10, steady@150000)")

    def __str__(self) -> str:
        return self.text

    @property
    def higher_is_ahead(self) -> bool:
        return self.name in ("final", "auc")

    @property
    def in_frames(self) -> bool:
        return self.name in ("reach", "rise")

    def values(self, runs: list[RunCurve], metric: str = "return") -> list[float]:
        """Each seed's value (``inf``: a ``reach``/``rise`` value its curve never got to)."""
        if self.name == "final":
            return [r.final_value(metric) for r in runs]
        if self.name == "auc":
            return seed_aucs(runs, metric)
        if self.name == "reach":
            return [_first_reach(r, self.args[0], metric) for r in runs]
        if self.name == "rise":
            starts, ends = ([_first_reach(r, v, metric) for r in runs] for v in self.args)
            return [end - start if np.isfinite(start) else math.inf for start, end in zip(starts, ends)]
        return [_mean_change(r, int(self.args[0]), metric) for r in runs]

    def redrawn(self, runs: list[RunCurve], metric: str, rng: np.random.Generator,
                draws: int = noise.NOISE_DRAWS) -> np.ndarray:
        """Each seed's value, as ``values`` computes it, on ``draws`` redraws of its evaluations from their own noise
        (``analysis.noise``): ``[draws, len(runs)]``."""
        curves, finals = zip(*(noise.redraw(r, metric, rng, draws) for r in runs))
        if self.name == "final":
            return np.stack(finals, axis=1)
        if self.name == "auc":  # (seed_aucs on every row: the common frames, the trapezoid per frame)
            frames = aggregate(runs, metric)[0]
            span = frames[-1] - frames[0]
            common = [noise.interp_rows(frames, r.frames, c) for r, c in zip(runs, curves)]
            return np.stack([np.trapezoid(c, frames, axis=1) / span if span > 0 else c[:, -1] for c in common], axis=1)
        if self.name in ("reach", "rise"):
            reach = [np.stack([noise.first_reach_rows(r.frames, c, v) for r, c in zip(runs, curves)], axis=1)
                     for v in self.args]
            if self.name == "reach":
                return reach[0]
            with np.errstate(invalid="ignore"):
                return np.where(np.isfinite(reach[0]), reach[1] - reach[0], np.inf)
        start = int(self.args[0])
        return np.stack([np.abs(np.diff(c[:, r.frames >= start], axis=1)).mean(axis=1) for r, c in zip(runs, curves)],
                        axis=1)

    def show(self, value: float) -> str:
        if not np.isfinite(value):
            return "never"
        return frames_text(int(round(value))) if self.in_frames else f"{value:.2f}"

    def show_signed(self, value: float) -> str:
        """A difference: ``+1.23``, ``-2.048k``."""
        return ("-" if value < 0 else "+") + self.show(abs(value))


def _first_reach(run: RunCurve, value: float, metric: str) -> float:
    """The table's "frames to threshold", on one seed's curve (``inf``: never)."""
    frames = frames_to_threshold(run.frames, run.metric(metric), value)
    return math.inf if frames is None else float(frames)


def _mean_change(run: RunCurve, start: int, metric: str) -> float:
    curve = run.metric(metric)[run.frames >= start]
    if len(curve) < 2:
        raise ConfigError(f"steady@{start}: run {run.path} has {len(curve)} evaluation(s) from frame {start} on; "
                          f"pick an earlier frame")
    return float(np.abs(np.diff(curve)).mean())


@dataclass(frozen=True)
class Claim:
    a: str  # a curve label, or "X - Y": the gain of curve X over curve Y, seed by seed
    op: str  # ">" (A ahead) or "~" (A about as good as B, or better)
    b: str
    measure: str = "final"
    margin: float | None = None  # "~" only: the equivalence margin the claim states, in the measure's units

    def __str__(self) -> str:
        within = f", within {self.margin:g}" if self.margin is not None else ""
        return f"{self.a} {self.op} {self.b} ({self.measure}{within})"

    @property
    def of_gains(self) -> bool:
        """Whether the claim compares gains ``X - Y`` (ahead: positive, whatever the measure)."""
        return len(_side(self.a)) == 2

    @property
    def higher_is_ahead(self) -> bool:
        return self.of_gains or Measure.parse(self.measure).higher_is_ahead

    @property
    def labels(self) -> set[str]:
        """The curves the claim reads."""
        return {label for side in (self.a, self.b) for label in _side(side)}


def _side(text: str) -> tuple[str, ...]:
    """``"X - Y"`` -> ``("X", "Y")``; a curve label -> ``(label,)``."""
    return tuple(part.strip() for part in text.split(" - ")) if " - " in text else (text,)


def separation_p(n: int, m: int) -> float:
    """The chance that n and m seeds of two equal curves separate completely in a given direction."""
    return 1.0 / math.comb(n + m, n)


@functools.lru_cache(maxsize=None)
def decision_chance(n: int, m: int) -> float:
    """The chance that n and m seeds of two equal curves are decided in a given direction: that their one-sided
    Mann-Whitney p-value is at most ``ALPHA`` (the rule's level; the noise rule can only lower it). The p-value of U = u
    is P(U >= u), so that chance is the largest p-value at most ``ALPHA``: 1/20 for 3 against 3, 2/56 for 5 against
    3, 12/252 for 5 against 5 (0 where even a complete separation is above it)."""
    counts: dict[int, int] = {}
    for chosen in itertools.combinations(range(n + m), n):  # (the ranks of A's seeds; U = their sum - n(n-1)/2)
        u = sum(chosen) - n * (n - 1) // 2
        counts[u] = counts.get(u, 0) + 1
    total, tail, chance = math.comb(n + m, n), 0, 0.0
    for u in sorted(counts, reverse=True):
        tail += counts[u]
        if tail / total > ALPHA + 1e-12:
            break
        chance = tail / total
    return chance


@dataclass(frozen=True)
class Judgement:
    claim: Claim
    verdict: str
    values_a: list[float]
    values_b: list[float]
    difference: Interval | None = None  # IQM(A) - IQM(B) in the measure's units (None: a seed never got there)
    improvement: float = math.nan  # P(a seed of A is ahead of a seed of B)
    p_ahead: float = math.nan  # exact one-sided Mann-Whitney p-values: A ahead of B, A behind B
    p_behind: float = math.nan
    stands: float = math.nan  # the share of redraws of the runs' evaluation noise the decision holds in (nan: none to test)

    @property
    def inside_noise(self) -> bool:
        """A separation at the level that does not stand the runs' own evaluation noise (``analysis.noise``)."""
        return self.stands < noise.STANDS

    @property
    def separation_p(self) -> float:
        return separation_p(len(self.values_a), len(self.values_b))

    def tests(self, figure: str) -> list[OneSidedTest]:
        """The claim's one-sided tests for a ``Family`` (none where the seeds are too few to decide anything):
        ``>`` tests both directions, ``~`` only its refutation."""
        if self.separation_p > ALPHA:
            return []
        name = str(self.claim)
        behind = self.p_behind <= self.p_ahead  # (the direction the noise test was run in, where one was)
        chance = decision_chance(len(self.values_a), len(self.values_b))
        tests = [OneSidedTest(figure, name, "refuted", self.p_behind, chance, self.verdict == "refuted",
                              self.inside_noise and behind)]
        if self.claim.op == ">":
            tests.insert(0, OneSidedTest(figure, name, "confirmed", self.p_ahead, chance,
                                         self.verdict == "confirmed", self.inside_noise and not behind))
        return tests

    def __str__(self) -> str:
        measure = Measure.parse(self.claim.measure)

        def span(values):
            if not all(np.isfinite(values)):  # (a mean with "never" in it is no number)
                return ", ".join(measure.show(v) for v in sorted(values))
            return f"{measure.show(float(np.mean(values)))} [{measure.show(min(values))}, {measure.show(max(values))}]"

        few = (f"; too few seeds to decide: a complete separation has p = {self.separation_p:.2f} > {ALPHA}"
               if self.separation_p > ALPHA else "")
        if self.inside_noise:
            few += (f"; inside the runs' evaluation noise: the separation holds in {self.stands:.0%} of "
                    f"{noise.NOISE_DRAWS} redraws of their evaluations, under {noise.STANDS:.0%}, so no decision")
        elif math.isfinite(self.stands):
            few += f"; it holds in {self.stands:.0%} of {noise.NOISE_DRAWS} redraws of the runs' evaluation noise"
        difference = ("no interval: a seed never got there" if self.difference is None else
                      f"{self.difference.show(fmt=measure.show_signed)} ({CONFIDENCE:.0%} bootstrap)")
        return (f"{self.claim}: {self.verdict} ({self.claim.a} {span(self.values_a)} against "
                f"{self.claim.b} {span(self.values_b)}, {len(self.values_a)} and {len(self.values_b)} seeds"
                f"{'' if self.claim.higher_is_ahead else ', lower is ahead'}{few}; IQM difference {difference}, "
                f"P(A ahead) = {self.improvement:.2f}, one-sided Mann-Whitney p = {self.p_ahead:.3g} for A ahead, "
                f"{self.p_behind:.3g} for A behind)")


def parse_claim(text: str) -> Claim:
    """``"A > B [measure]"`` or ``"A ~ B [measure] [within M]"``, A and B curve labels as the figure's legend and
    table name them, or ``"X - Y"`` gains; the measure (``MEASURES``) defaults to ``final``; ``within M``, an
    equivalence margin in the measure's units."""
    match = _CLAIM.match(text)
    if not match:
        raise ConfigError(f"claim {text!r} is not 'A > B [measure]' or 'A ~ B [measure] [within M]' (A, B: curve "
                          f"labels; measures: {MEASURES})")
    margin = None
    if match["margin"] is not None:
        if match["op"] != "~":
            raise ConfigError(f"claim {text!r}: a margin ('within M') belongs to a claim of equality, 'A ~ B'")
        if not re.fullmatch(_NUMBER, match["margin"]) or float(match["margin"]) <= 0:
            raise ConfigError(f"claim {text!r}: the margin {match['margin']!r} is not a positive number "
                              f"(e.g. 'a ~ b final within 1.0')")
        margin = float(match["margin"])
    claim = Claim(match["a"], match["op"], match["b"], match["measure"] or "final", margin)
    Measure.parse(claim.measure)
    if len(_side(claim.a)) != len(_side(claim.b)) or any(len(_side(s)) > 2 for s in (claim.a, claim.b)):
        raise ConfigError(f"claim {text!r}: a gain 'X - Y' is compared with another gain ('X - Y > Z - W auc')")
    return claim


def _gains(side: str, curves: dict[str, list[RunCurve]], measure: Measure, metric: str,
           values=None) -> np.ndarray:
    """One side of a claim: a curve's seed values, or each seed's gain of X over Y (ahead: positive). ``values(runs)``
    gives a curve's seed values along the last axis (default ``measure.values``; ``Measure.redrawn``'s rows)."""
    values = values or (lambda runs: np.asarray(measure.values(runs, metric), dtype=float))
    labels = _side(side)
    if len(labels) == 1:
        return values(curves[labels[0]])
    x, y = ({r.config.get("seed"): column for r, column in zip(curves[label], np.moveaxis(values(curves[label]), -1, 0))}
            for label in labels)
    common = sorted(set(x) & set(y), key=str)
    if not common:
        raise ConfigError(f"'{side}': the curves {labels[0]!r} and {labels[1]!r} share no seed to pair")
    sign = 1.0 if measure.higher_is_ahead else -1.0
    with np.errstate(invalid="ignore"):
        gains = np.stack([sign * (x[seed] - y[seed]) for seed in common], axis=-1)
    if not np.isfinite(gains).all():
        raise ConfigError(f"'{side}' on {measure}: a seed of one curve never reached the value, so its gain is "
                          f"undefined; pick a value every seed reaches")
    return gains


def _stands(claim: Claim, curves: dict[str, list[RunCurve]], measure: Measure, metric: str, ahead: bool) -> float:
    """The share of redraws of every run's evaluations (``analysis.noise``) in which the decision still holds: A's
    seeds ahead of B's (``ahead``; behind otherwise) at a one-sided Mann-Whitney p of at most ``ALPHA``."""
    rng = np.random.default_rng(noise.NOISE_SEED)
    redrawn = {}  # (a curve read by both sides, as in 'A - B > A - C', is redrawn once)

    def values(runs):
        key = id(runs)
        if key not in redrawn:
            redrawn[key] = measure.redrawn(runs, metric, rng)
        return redrawn[key]

    a, b = (_gains(side, curves, measure, metric, values) for side in (claim.a, claim.b))
    if not claim.higher_is_ahead:
        a, b = -a, -b
    p = mann_whitney_p_rows(a, b) if ahead else mann_whitney_p_rows(b, a)
    return float((p <= ALPHA + 1e-12).mean())


def judge(claim: Claim, curves: dict[str, list[RunCurve]], metric: str = "return") -> Judgement:
    """The verdict on ``claim`` over one figure's ``{label: runs}``."""
    for label in sorted(claim.labels):
        if label not in curves:
            head, _, last = label.rpartition(" ")
            if head in curves and last in ("online", "mixed", "offline"):  # (a figure of one data mode names none)
                hint = f" (it holds no {last} runs: where all its runs share one data mode, its curves do not name it)"
            else:
                hint = f" ({last!r} is no measure: {MEASURES})" if head in curves else ""
            raise ConfigError(f"no curve {label!r} in this figure{hint}; its curves: {', '.join(sorted(curves))}")
    measure = Measure.parse(claim.measure)
    a, b = ([float(v) for v in _gains(side, curves, measure, metric)] for side in (claim.a, claim.b))
    ahead_a, ahead_b = ([v if claim.higher_is_ahead else -v for v in values] for values in (a, b))
    decidable = separation_p(len(a), len(b)) <= ALPHA
    p_ahead, p_behind = mann_whitney_p(ahead_a, ahead_b), mann_whitney_p(ahead_b, ahead_a)
    above, below = decidable and p_ahead <= ALPHA + 1e-12, decidable and p_behind <= ALPHA + 1e-12
    stands = _stands(claim, curves, measure, metric, above) if (above or below) else math.nan
    if stands < noise.STANDS:  # (inside the runs' own evaluation noise: no decision)
        above = below = False
    difference = difference_interval(a, b) if np.isfinite(a + b).all() else None
    if claim.op == ">":
        verdict = "confirmed" if above else "refuted" if below else "not distinguishable"
    elif below:
        verdict = "refuted"
    elif not decidable:  # (too few seeds for a refutation to decide anything: nor an equivalence, then)
        verdict = "not distinguishable"
    elif claim.margin is not None and difference is not None and -claim.margin < difference.low \
            and difference.high < claim.margin:
        verdict = f"equivalent within {claim.margin:g}"
    else:
        verdict = "not refuted"  # (no refutation is no evidence of equality: that needs a margin the interval is in)
    return Judgement(claim, verdict, a, b, difference, probability_of_improvement(ahead_a, ahead_b), p_ahead, p_behind,
                     stands)
