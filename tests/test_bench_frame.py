"""benchmarks/bench_frame.py's counts: the critic evaluations of an update are the target search's candidates plus the
re-scores and the gradient step, state by state, on the path the trainer takes (the plain-tensor update for the lean
recipes), and the cheap recipe's compute a frame is a tenth of tuned_v1's or less."""
import importlib.util

import pytest

from test_end_to_end import ROOT


@pytest.fixture(scope="module")
def bench_frame():
    spec = importlib.util.spec_from_file_location("bench_frame", ROOT / "benchmarks" / "bench_frame.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_counts_follow_the_search_and_the_recipes_cost_ratio(bench_frame):
    batch = 256
    late = bench_frame.counted("lean_late", "reacher", ["threads=1"])
    # remembered + mu(s') + 6 local + 4 uniform candidates, the re-scores by theta1 and theta2, the gradient step's pass
    assert late["update_pairs"] == batch * (1 + 1 + 6 + 4 + 2 + 1)
    tuned = bench_frame.counted("tuned_v1", "reacher", ["threads=1"])
    assert tuned["update_pairs"] == batch * (64 * 3 + 2 + 1)  # the CEM's 3 rounds of 64, then the same three
    assert tuned["gflop_per_frame"] / late["gflop_per_frame"] >= 10
