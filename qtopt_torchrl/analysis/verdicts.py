"""A paper's finding, decided by the seed ranges: "confirmed", "refuted" or "not distinguishable".

A claim compares two curves of a figure on one measure, each seed counted once:

- ``A > B final``: A's final evaluation is higher. ``auc`` instead of ``final``: the area under the
  evaluation curve (its mean over training, the table's "AUC"), the paper's "learning efficiency".
  Confirmed when every seed of A is ahead of every seed of B, refuted when every seed of A is behind every
  seed of B, not distinguishable when the ranges overlap.
- ``A ~ B final``: A is about as good as B (or better). Refuted only when every seed of A is behind every
  seed of B; confirmed otherwise, where the seeds are enough for that refutation to be a decision (below).
- The other measures, for the paper's claims about the shape of a curve (fewer, or less, is ahead):
  ``reach=V``, the frame at which a seed's smoothed curve (the plots' Savitzky-Golay filter) first reaches V
  ("starts the climb earlier": ``reach=0``; a seed that never does is behind every seed that does);
  ``rise=V0:V1``, its frames from its first V0 to its first V1 ("a steeper climb"); ``steady@F``, its mean
  change between consecutive (unsmoothed) evaluations from frame F on ("adds instability").
- ``A - B > C - D auc``: each seed's gain of A over B (the same seed's two runs, on the measure, ahead being
  positive) against each seed's gain of C over D ("PER helps Q2R-Opt more than QT-Opt"). Pairing by seed
  takes out what a seed does to both runs, which the four curves' own ranges carry.

With three seeds a side, complete separation is what a one-sided Mann-Whitney test at p = 1/20 = 0.05
asks (one of the 20 ways to split six values into two threes), so "confirmed" and "refuted" are
decisions at that level and "not distinguishable" is no decision, not evidence of equality. With fewer seeds
complete separation is likelier by chance (1 / C(n + m, n): 0.1 for 2 against 3, 0.5 for one seed a side, as in
the paper's Fig. 2), so a separation above ``ALPHA`` decides nothing: the verdict stays "not distinguishable" and
says that the seeds are too few. That holds for ``~`` too: where no refutation is possible, no confirmation is.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from qtopt_torchrl.analysis.curves import RunCurve, frames_text, frames_to_threshold, seed_aucs
from qtopt_torchrl.errors import ConfigError

ALPHA = 0.05  # the largest chance of a complete separation between equal curves that counts as a decision
_MEASURE = r"final|auc|(?:reach|rise)=\S*|steady@\S*"
_CLAIM = re.compile(rf"^\s*(?P<a>.+?)\s+(?P<op>[>~])\s+(?P<b>.+?)(?:\s+(?P<measure>{_MEASURE}))?\s*$")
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

    def show(self, value: float) -> str:
        if not np.isfinite(value):
            return "never"
        return frames_text(int(round(value))) if self.in_frames else f"{value:.2f}"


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

    def __str__(self) -> str:
        return f"{self.a} {self.op} {self.b} ({self.measure})"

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


@dataclass(frozen=True)
class Judgement:
    claim: Claim
    verdict: str
    values_a: list[float]
    values_b: list[float]

    @property
    def separation_p(self) -> float:
        return separation_p(len(self.values_a), len(self.values_b))

    def __str__(self) -> str:
        measure = Measure.parse(self.claim.measure)

        def span(values):
            if not all(np.isfinite(values)):  # (a mean with "never" in it is no number)
                return ", ".join(measure.show(v) for v in sorted(values))
            return f"{measure.show(float(np.mean(values)))} [{measure.show(min(values))}, {measure.show(max(values))}]"

        few = (f"; too few seeds to decide: a complete separation has p = {self.separation_p:.2f} > {ALPHA}"
               if self.separation_p > ALPHA else "")
        return (f"{self.claim}: {self.verdict} ({self.claim.a} {span(self.values_a)} against "
                f"{self.claim.b} {span(self.values_b)}, {len(self.values_a)} and {len(self.values_b)} seeds"
                f"{'' if self.claim.higher_is_ahead else ', lower is ahead'}{few})")


def parse_claim(text: str) -> Claim:
    """``"A > B [measure]"`` or ``"A ~ B [measure]"``, A and B curve labels as the figure's legend and table name
    them, or ``"X - Y"`` gains; the measure (``MEASURES``) defaults to ``final``."""
    match = _CLAIM.match(text)
    if not match:
        raise ConfigError(f"claim {text!r} is not 'A > B [measure]' or 'A ~ B [measure]' (A, B: curve labels; "
                          f"measures: {MEASURES})")
    claim = Claim(match["a"], match["op"], match["b"], match["measure"] or "final")
    Measure.parse(claim.measure)
    if len(_side(claim.a)) != len(_side(claim.b)) or any(len(_side(s)) > 2 for s in (claim.a, claim.b)):
        raise ConfigError(f"claim {text!r}: a gain 'X - Y' is compared with another gain ('X - Y > Z - W auc')")
    return claim


def _gains(side: str, curves: dict[str, list[RunCurve]], measure: Measure, metric: str) -> list[float]:
    """One side of a claim: a curve's seed values, or each seed's gain of X over Y (ahead: positive)."""
    labels = _side(side)
    if len(labels) == 1:
        return measure.values(curves[labels[0]], metric)
    x, y = ({r.config.get("seed"): v for r, v in zip(curves[label], measure.values(curves[label], metric))}
            for label in labels)
    common = sorted(set(x) & set(y), key=str)
    if not common:
        raise ConfigError(f"'{side}': the curves {labels[0]!r} and {labels[1]!r} share no seed to pair")
    sign = 1.0 if measure.higher_is_ahead else -1.0
    gains = [sign * (x[seed] - y[seed]) for seed in common]
    if not all(np.isfinite(gains)):
        raise ConfigError(f"'{side}' on {measure}: a seed of one curve never reached the value, so its gain is "
                          f"undefined; pick a value every seed reaches")
    return gains


def judge(claim: Claim, curves: dict[str, list[RunCurve]], metric: str = "return") -> Judgement:
    """The verdict on ``claim`` over one figure's ``{label: runs}``."""
    for label in sorted(claim.labels):
        if label not in curves:
            head, _, last = label.rpartition(" ")
            hint = f" ({last!r} is no measure: {MEASURES})" if head in curves else ""
            raise ConfigError(f"no curve {label!r} in this figure{hint}; its curves: {', '.join(sorted(curves))}")
    measure = Measure.parse(claim.measure)
    a, b = (_gains(side, curves, measure, metric) for side in (claim.a, claim.b))
    ahead_a, ahead_b = ([v if claim.higher_is_ahead else -v for v in values] for values in (a, b))
    decidable = separation_p(len(a), len(b)) <= ALPHA
    above, below = decidable and min(ahead_a) > max(ahead_b), decidable and max(ahead_a) < min(ahead_b)
    if claim.op == ">":
        verdict = "confirmed" if above else "refuted" if below else "not distinguishable"
    else:
        # (too few seeds for a refutation to decide anything: then "about as good" is not confirmed either)
        verdict = "refuted" if below else "confirmed" if decidable else "not distinguishable"
    return Judgement(claim, verdict, a, b)
