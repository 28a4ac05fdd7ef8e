"""rliable's aggregates, claims of equality with a margin, exact Mann-Whitney p-values, and the corrections a
family of claims is read under (Holm, Benjamini-Hochberg), each against values computed by hand."""
import json
import subprocess
import sys

import numpy as np
import pytest

from qtopt_torchrl.analysis import group_runs, scan
from qtopt_torchrl.analysis.statistics import (
    BOOTSTRAP_REPS,
    Family,
    OneSidedTest,
    benjamini_hochberg,
    difference_interval,
    holm,
    iqm_interval,
    mann_whitney_p,
    mann_whitney_p_rows,
    probability_of_improvement,
    scores_table,
)
from qtopt_torchrl.analysis.verdicts import decision_chance, judge, parse_claim
from qtopt_torchrl.errors import ConfigError

from test_analysis import FRAMES, _claim_sweep, _fake_run
from test_end_to_end import ROOT


def test_holm_against_a_hand_computed_example():
    # sorted: 0.005 <= 0.05/4, 0.01 <= 0.05/3, then 0.03 > 0.05/2: stop (0.04 is not rejected though <= 0.05)
    assert holm([0.01, 0.04, 0.03, 0.005], 0.05) == [True, False, False, True]
    # the smallest fails its 0.05/4 = 0.0125: nothing is rejected, whatever follows
    assert holm([0.02, 0.03, 0.04, 0.045], 0.05) == [False] * 4
    assert holm([], 0.05) == []


def test_benjamini_hochberg_against_a_hand_computed_example():
    # thresholds k * 0.05 / 4 = 0.0125, 0.025, 0.0375, 0.05: every sorted p is under its own
    assert benjamini_hochberg([0.01, 0.04, 0.03, 0.005], 0.05) == [True] * 4
    # step-up: the smallest (0.02 > 0.0125) fails its own threshold, but the largest k that passes is 4 (0.045 <= 0.05),
    # so all four are rejected (where Holm rejects none)
    assert benjamini_hochberg([0.02, 0.03, 0.04, 0.045], 0.05) == [True] * 4
    # only k = 1 passes (0.001 <= 0.0125); 0.03 > 0.025, 0.04 > 0.0375, 0.06 > 0.05
    assert benjamini_hochberg([0.06, 0.001, 0.04, 0.03], 0.05) == [False, True, False, False]


def test_exact_mann_whitney_p_values():
    assert mann_whitney_p([4, 5, 6], [1, 2, 3]) == pytest.approx(1 / 20)  # one split of 20 separates this far
    assert mann_whitney_p([3, 5, 6], [1, 2, 4]) == pytest.approx(2 / 20)  # U = 8: it and the complete separation
    assert mann_whitney_p([1, 2, 3], [4, 5, 6]) == pytest.approx(1.0)  # every split has U >= 0
    assert mann_whitney_p([5, 6, 7, 8, 9], [0, 1, 2, 3, 4]) == pytest.approx(1 / 252)
    assert mann_whitney_p([np.inf, 5, 6], [1, 2, 3]) == pytest.approx(1 / 20)  # "never" (ahead: +inf) ranks like any value


def test_iqm_interval_is_rliables_and_reproducible():
    values = [3.92, 5.0, 5.52]
    state = np.random.get_state()
    first = iqm_interval(values)
    assert first == iqm_interval(values)  # the bootstrap's seed is fixed
    assert all(np.array_equal(x, y) for x, y in zip(state, np.random.get_state()))  # and the caller's left as it was
    # three seeds: nothing to trim (IQM = mean), and each extreme is a resample's mean 1/27 > 2.5% of the time
    assert first.point == pytest.approx(np.mean(values)) and (first.low, first.high) == (3.92, 5.52)
    # eight seeds: the IQM is the mean of the middle four, and the interval lies strictly inside the range
    wide = iqm_interval([0, 1, 2, 3, 4, 5, 6, 100])
    assert wide.point == pytest.approx(3.5) and 0 < wide.low < wide.point < wide.high < 100
    with pytest.raises(ConfigError, match="finite"):
        iqm_interval([1.0, np.inf])


def test_difference_interval_and_probability_of_improvement():
    a, b = [3.92, 5.0, 5.52], [0.1, 0.3, 1.23]
    diff = difference_interval(a, b)
    assert diff.point == pytest.approx(np.mean(a) - np.mean(b)) and diff == difference_interval(a, b)
    assert min(a) - max(b) <= diff.low < diff.point < diff.high <= max(a) - min(b)
    assert probability_of_improvement(a, b) == 1.0
    assert probability_of_improvement([1, 4], [2, 3]) == pytest.approx(0.5)  # 1 < both, 4 > both
    assert probability_of_improvement([2, 3], [2, 1]) == pytest.approx(3.5 / 4)  # a tie counts half


def test_a_claim_of_equality_states_its_margin(tmp_path):
    curves = _claim_sweep(tmp_path, [5.0, 5.1, 5.2], [5.05, 5.15, 5.25])
    close = judge(parse_claim("a ~ b final within 0.5"), curves)
    assert close.verdict == "equivalent within 0.5" and -0.5 < close.difference.low < close.difference.high < 0.5
    assert str(close).startswith("a ~ b (final, within 0.5): equivalent within 0.5")
    tight = judge(parse_claim("a ~ b final within 0.1"), curves)  # the interval reaches past -0.1
    assert tight.verdict == "not refuted" and tight.difference.low < -0.1
    assert judge(parse_claim("a ~ b within 0.5"), curves).verdict == "equivalent within 0.5"  # final by default
    assert judge(parse_claim("a ~ b final"), curves).verdict == "not refuted"  # no margin: no evidence of equality
    for bad in ("a > b final within 1", "a ~ b final within -1", "a ~ b final within x"):
        with pytest.raises(ConfigError, match="margin"):
            parse_claim(bad)


def test_equivalence_needs_seeds_enough_to_decide(tmp_path):
    curves = _claim_sweep(tmp_path, [5.0], [5.0])  # one seed a side: identical, but p = 0.5 for any separation
    result = judge(parse_claim("a ~ b final within 1"), curves)
    assert result.verdict == "not distinguishable" and "too few seeds" in str(result)
    assert result.tests("figX") == []  # nor is it a test of the family


def test_a_claims_tests_for_the_family(tmp_path):
    curves = _claim_sweep(tmp_path, [5, 6, 7], [1, 2, 3])
    above = judge(parse_claim("a > b final"), curves).tests("figX")
    assert [(t.direction, t.decided) for t in above] == [("confirmed", True), ("refuted", False)]
    assert above[0].p == pytest.approx(0.05) and above[1].p == pytest.approx(1.0)
    assert all(t.chance == pytest.approx(0.05) for t in above)
    (same,) = judge(parse_claim("a ~ b final"), curves).tests("figX")
    assert same.direction == "refuted" and not same.decided


def test_a_family_summary_counts_tests_chance_and_survivors(tmp_path):
    path = tmp_path / "family.jsonl"
    Family.append(path, [OneSidedTest("f", "x > y (auc)", "confirmed", 0.001, 0.05, True),
                         OneSidedTest("f", "x > y (auc)", "refuted", 1.0, 0.05, False),
                         OneSidedTest("f", "u ~ v (final)", "refuted", 0.05, 0.05, True)])
    Family.append(path, [OneSidedTest("f", "u ~ v (final)", "refuted", 0.5, 0.05, False)])  # judged again: the latest counts
    summary = Family.read(path, 0.05).summary()
    assert "2 claims, 3 one-sided tests at level 0.05" in summary
    assert "decisions: 1 (1 confirmed, 0 refuted)" in summary
    assert "expected by chance alone, were no curve different from another: 0.15" in summary
    # Holm: 0.001 <= 0.05/3 is rejected; 0.5 > 0.05/2 stops. BH: 0.001 <= 0.05/3 only.
    assert "surviving Holm: 1: f: x > y (auc) confirmed (p = 0.001)" in summary
    assert "surviving Benjamini-Hochberg: 1" in summary
    with pytest.raises(ConfigError, match="no test"):
        (tmp_path / "empty").write_text("")
        Family.read(tmp_path / "empty", 0.05)


def test_compare_gathers_a_family_and_table_prints_rliables_aggregates(tmp_path):
    _claim_sweep(tmp_path / "runs", [5, 6, 7], [1, 2, 3])
    cli = [sys.executable, "-m", "qtopt_torchrl.analysis"]
    family = tmp_path / "family.jsonl"
    out = subprocess.run([*cli, "compare", str(tmp_path / "runs"), "a > b final", "a ~ b auc", "--family", str(family)],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "a > b (final): confirmed" in out.stdout and "IQM difference +4.00 [" in out.stdout
    assert "P(A ahead) = 1.00" in out.stdout and "p = 0.05 for A ahead" in out.stdout
    assert [json.loads(line)["direction"] for line in family.read_text().splitlines()] == ["confirmed", "refuted", "refuted"]
    summary = subprocess.run([*cli, "family", str(family)], capture_output=True, text=True, cwd=ROOT)
    assert summary.returncode == 0, summary.stderr
    assert "2 claims, 3 one-sided tests" in summary.stdout and "surviving Holm: 0" in summary.stdout
    table = subprocess.run([*cli, "table", str(tmp_path / "runs")], capture_output=True, text=True, cwd=ROOT)
    assert table.returncode == 0, table.stderr
    # a's finals 5, 6, 7: IQM 6 and, three seeds, the interval their range
    assert "| a | 3 | 6.00 [5.00, 7.00] |" in table.stdout and f"{BOOTSTRAP_REPS:,} resamples" in table.stdout


def test_scores_table_on_more_seeds_trims(tmp_path):
    for seed, final in enumerate([0, 1, 2, 3, 100]):  # one outlier: the IQM of 5 drops the lowest and the highest
        _fake_run(tmp_path / f"a{seed}", "a", seed, np.linspace(-20, final, len(FRAMES)))
    md = scores_table(group_runs(scan(tmp_path).runs)["figX"])
    assert "| a | 5 | 2.00 [" in md and "three seeds or fewer" not in md


def _finals_with_noise(root, curve_finals: dict, stderr: float):
    """Runs whose ``final_eval.json`` holds the given finals with the given standard error (100 episodes)."""
    for name, finals in curve_finals.items():
        for seed, final in enumerate(finals):
            path = root / f"{name}{seed}"
            _fake_run(path, name, seed, np.linspace(-20, final, len(FRAMES)))
            (path / "final_eval.json").write_text(json.dumps(
                {"episodes": 100, "mean": final, "std": stderr * 10, "stderr": stderr, "mean_episode_length": 150.0}))
    return group_runs(scan(root).runs)["figX"]


def test_a_separation_inside_the_runs_evaluation_noise_decides_nothing(tmp_path):
    """Three seeds a side that separate completely (p = 1/20) by 0.1, where each final carries a standard error of 1:
    evaluated again, the same agents would part the other way about as often, so no decision; the same seeds with a
    standard error of 0.01 are confirmed, and the family counts the first as inside the noise."""
    finals = {"a": [5.1, 5.2, 5.3], "b": [4.8, 4.9, 5.0]}
    noisy = judge(parse_claim("a > b final"), _finals_with_noise(tmp_path / "noisy", finals, 1.0))
    assert noisy.p_ahead == pytest.approx(1 / 20)
    assert noisy.verdict == "not distinguishable" and noisy.inside_noise and noisy.stands < 0.95
    assert "inside the runs' evaluation noise" in str(noisy)
    confirmed, refuted = noisy.tests("figX")
    assert confirmed.inside_noise and not confirmed.decided and not refuted.inside_noise
    quiet = judge(parse_claim("a > b final"), _finals_with_noise(tmp_path / "quiet", finals, 0.01))
    assert quiet.verdict == "confirmed" and quiet.stands > 0.99 and not quiet.inside_noise
    # a refutation is held to the same rule
    assert judge(parse_claim("b ~ a final"), _finals_with_noise(tmp_path / "noisy2", finals, 1.0)).verdict == "not refuted"
    path = tmp_path / "family.jsonl"
    Family.append(path, noisy.tests("figX"))
    assert "inside the runs' evaluation noise, so undecided: 1\n  figX: a > b (final) confirmed" in Family.read(path, 0.05).summary()


def test_a_decision_at_five_seeds_a_side_is_the_mann_whitney_tests(tmp_path):
    """Five against five decide at p <= 0.05 without a complete separation: one seed of b above one of a gives
    U = 24 of 25 and p = 2/252; three such crossings (p = 7/252 = 0.028) still decide, five (p = 19/252) do not."""
    curves = _claim_sweep(tmp_path / "one", [3, 5, 6, 7, 8], [0, 1, 2, 2.5, 4])
    one = judge(parse_claim("a > b final"), curves)
    assert one.p_ahead == pytest.approx(2 / 252) and one.verdict == "confirmed"
    three = judge(parse_claim("a > b final"), _claim_sweep(tmp_path / "three", [3, 5, 6, 7, 8], [0, 1, 2, 4, 5.5]))
    assert three.p_ahead == pytest.approx(7 / 252) and three.verdict == "confirmed"
    five = judge(parse_claim("a > b final"), _claim_sweep(tmp_path / "five", [3, 5, 6, 7, 8], [0, 1, 2, 5.5, 6.5]))
    assert five.p_ahead == pytest.approx(19 / 252) and five.verdict == "not distinguishable"
    # what equal curves would decide by chance, for the family: P(p <= 0.05) = 12/252 here, not a separation's 1/252
    assert all(t.chance == pytest.approx(12 / 252) for t in one.tests("figX"))
    assert decision_chance(3, 3) == pytest.approx(1 / 20) and decision_chance(5, 3) == pytest.approx(2 / 56)
    assert decision_chance(2, 3) == 0.0  # (a complete separation is p = 1/10: nothing decides)


def test_mann_whitney_p_rows_is_mann_whitney_p_of_each_row():
    rng = np.random.default_rng(3)
    a, b = rng.integers(0, 4, (50, 3)).astype(float), rng.integers(0, 4, (50, 4)).astype(float)
    a[::7, 0], b[::5, 1] = np.inf, np.inf  # ties, and "never" on both sides
    assert np.allclose(mann_whitney_p_rows(a, b), [mann_whitney_p(x, y) for x, y in zip(a, b)])


def test_the_redrawn_auc_carries_its_evaluations_standard_error(tmp_path):
    """An AUC is the trapezoid mean of K evaluations, each with standard error s / sqrt(episodes): redrawn, its spread
    is sqrt(sum_i w_i^2) s / sqrt(episodes), with w_i = 1 / (K - 1) inside and half that at the two ends."""
    from qtopt_torchrl.analysis.noise import point_noise
    from qtopt_torchrl.analysis.verdicts import Measure

    path = tmp_path / "r"
    _fake_run(path, "a", 0, np.linspace(-20, 5, len(FRAMES)), eval={"episodes": 10})
    text = (path / "eval.csv").read_text().splitlines()
    rows = [text[0]] + [",".join(line.split(",")[:4] + ["6.0"] + line.split(",")[5:]) for line in text[1:]]
    (path / "eval.csv").write_text("\n".join(rows) + "\n")  # each evaluation's episodes: std 6
    runs = group_runs(scan(tmp_path).runs)["figX"]["a"]
    assert np.allclose(point_noise(runs[0]), 6 / np.sqrt(10))
    k = len(FRAMES)
    weights = np.full(k, 1 / (k - 1))
    weights[[0, -1]] /= 2
    expected = np.sqrt((weights ** 2).sum()) * 6 / np.sqrt(10)
    redrawn = Measure.parse("auc").redrawn(runs, "return", np.random.default_rng(0), draws=20000)
    assert redrawn.mean() == pytest.approx(Measure.parse("auc").values(runs)[0], abs=0.02)
    assert redrawn.std() == pytest.approx(expected, rel=0.03)
