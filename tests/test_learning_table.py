"""benchmarks/learning_table.py: frames to a late-curve average and the seed summary of docs/learning.md."""
import importlib.util
import json

import pytest

from tests.conftest import ROOT


def _table():
    spec = importlib.util.spec_from_file_location("learning_table", ROOT / "benchmarks" / "learning_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(path, returns, final=None):
    path.mkdir()
    lines = ["frames,updates,wall_time_s,return_mean"]
    lines += [f"{1000 * (i + 1)},{i},{60.0 * (i + 1)},{r}" for i, r in enumerate(returns)]
    (path / "eval.csv").write_text("\n".join(lines) + "\n")
    if final is not None:
        (path / "final_eval.json").write_text(json.dumps({"mean": final, "stderr": 0.5}))
    return path


def test_frames_to_a_late_curve_average_and_the_seed_summary(tmp_path, capsys):
    table = _table()
    # window 3: the trailing means are 1, 2, 3, 4 (>= 3.5 first at the 6th evaluation) and 0, 0, 0, 0
    a = _run(tmp_path / "a", [0, 1, 2, 3, 4, 5], final=4.0)
    b = _run(tmp_path / "b", [0, 0, 0, 0, 0, 0], final=1.0)
    c = _run(tmp_path / "c", [10, 0, 10, 0, 10, 0, 10, 0], final=7.0)  # trailing means 6.67, 3.33, ...
    assert table.first_reaching(table.read_curve(a), 3.5, 3) == (6000, 360.0)
    assert table.first_reaching(table.read_curve(b), 3.5, 3) == (None, None)
    assert table.first_reaching(table.read_curve(c), 3.5, 3) == (3000, 180.0)
    rows = [table.row("x", run, 3.5, 3) for run in (a, c)]
    summary = table.summary("x", rows)
    assert summary["finals"] == (pytest.approx(5.5), 4.0, 7.0)
    assert summary["reach_frames"] == (pytest.approx(4500), 3000, 6000)
    assert table.summary("y", [table.row("y", run, 3.5, 3) for run in (a, b)])["reach_frames"] is None
    table.main([f"both={a},{c}", f"flat={b}", "--threshold", "3.5", "--window", "3", "--plot",
                str(tmp_path / "curves.png")])
    out = capsys.readouterr().out
    assert "| both | 2 | 5.50 [4.00, 7.00] |" in out and "| flat | 6k | 1.00 ± 0.50 |" in out
    assert (tmp_path / "curves.png").stat().st_size > 0
