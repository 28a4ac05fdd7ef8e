"""A paper's finding, decided by the seed ranges: "confirmed", "refuted" or "not distinguishable".

A claim compares two curves of a figure on one measure, each seed counted once:

- ``A > B final``: A's final evaluation is higher. ``auc`` instead of ``final``: the area under the
  evaluation curve (its mean over training, the table's "AUC"), the paper's "learning efficiency".
  Confirmed when every seed of A is above every seed of B, refuted when every seed of A is below every
  seed of B, not distinguishable when the ranges overlap.
- ``A ~ B final``: A is about as good as B (or better). Refuted only when every seed of A is below every
  seed of B; confirmed otherwise.

With three seeds a side, complete separation is what a one-sided Mann-Whitney test at p = 1/20 = 0.05
asks (one of the 20 ways to split six values into two threes), so "confirmed" and "refuted" are
decisions at that level and "not distinguishable" is no decision, not evidence of equality. With fewer seeds
complete separation is likelier by chance (1 / C(n + m, n): 0.1 for 2 against 3, 0.5 for one seed a side, as in
the paper's Fig. 2), so a separation above ``ALPHA`` decides nothing: the verdict stays "not distinguishable" and
says that the seeds are too few.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from qtopt_torchrl.analysis.curves import RunCurve, seed_aucs
from qtopt_torchrl.errors import ConfigError

MEASURES = ("final", "auc")
ALPHA = 0.05  # the largest chance of a complete separation between equal curves that counts as a decision
_CLAIM = re.compile(r"^\s*(?P<a>.+?)\s+(?P<op>[>~])\s+(?P<b>.+?)(?:\s+(?P<measure>final|auc))?\s*$")


@dataclass(frozen=True)
class Claim:
    a: str
    op: str  # ">" (A ahead) or "~" (A about as good as B, or better)
    b: str
    measure: str = "final"

    def __str__(self) -> str:
        return f"{self.a} {self.op} {self.b} ({self.measure})"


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
        def span(values):
            return f"{np.mean(values):.2f} [{min(values):.2f}, {max(values):.2f}]"

        few = (f"; too few seeds to decide: a complete separation has p = {self.separation_p:.2f} > {ALPHA}"
               if self.separation_p > ALPHA else "")
        return (f"{self.claim}: {self.verdict} ({self.claim.a} {span(self.values_a)} against "
                f"{self.claim.b} {span(self.values_b)}, {len(self.values_a)} and {len(self.values_b)} seeds{few})")


def parse_claim(text: str) -> Claim:
    """``"A > B [final|auc]"`` or ``"A ~ B [final|auc]"`` (curve labels as the figure's legend and table name them)."""
    match = _CLAIM.match(text)
    if not match:
        raise ConfigError(f"claim {text!r} is not 'A > B [final|auc]' or 'A ~ B [final|auc]' (A, B: curve labels)")
    return Claim(match["a"], match["op"], match["b"], match["measure"] or "final")


def seed_values(runs: list[RunCurve], measure: str, metric: str = "return") -> list[float]:
    """Each seed's final evaluation, or its area under the curve over the frames every seed of the curve covers."""
    if measure == "final":
        return [r.final_value(metric) for r in runs]
    return seed_aucs(runs, metric)


def judge(claim: Claim, curves: dict[str, list[RunCurve]], metric: str = "return") -> Judgement:
    """The verdict on ``claim`` over one figure's ``{label: runs}``."""
    for label in (claim.a, claim.b):
        if label not in curves:
            raise ConfigError(f"no curve {label!r} in this figure; its curves: {', '.join(sorted(curves))}")
    a, b = (seed_values(curves[label], claim.measure, metric) for label in (claim.a, claim.b))
    decidable = separation_p(len(a), len(b)) <= ALPHA
    above, below = decidable and min(a) > max(b), decidable and max(a) < min(b)
    if claim.op == ">":
        verdict = "confirmed" if above else "refuted" if below else "not distinguishable"
    else:
        verdict = "refuted" if below else "confirmed"
    return Judgement(claim, verdict, a, b)
