"""Each run records the code it ran: the package's git commit and whether its tree was clean (``machine.json``);
``analysis table`` flags runs that lack it and curves whose seeds ran different commits."""
import json
import subprocess

import numpy as np

from qtopt_torchrl.analysis import group_runs, scan, table
from qtopt_torchrl.machine import NUMERICS_KEYS, code_version, record_machine, run_code

from test_analysis import FRAMES, _fake_run

GIT = ["git", "-c", "user.email=t@example.com", "-c", "user.name=t", "-c", "commit.gpgsign=false"]


def _checkout(root):
    """A git repository holding a package directory, as the project's checkout holds qtopt_torchrl/."""
    package = root / "pkg"
    package.mkdir(parents=True)
    (package / "m.py").write_text("x = 1\n")
    subprocess.run([*GIT, "init", "-q", str(root)], check=True)
    subprocess.run([*GIT, "-C", str(root), "add", "."], check=True)
    subprocess.run([*GIT, "-C", str(root), "commit", "-q", "-m", "one"], check=True)
    return package


def _head(root):
    return subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()


def test_the_commit_and_the_trees_state_are_recorded(tmp_path):
    package = _checkout(tmp_path / "repo")
    assert code_version(package) == {"commit": _head(tmp_path / "repo"), "tree_clean": True}
    (package / "m.py").write_text("x = 2\n")  # an uncommitted change
    assert code_version(package)["tree_clean"] is False
    subprocess.run(["git", "-C", str(tmp_path / "repo"), "checkout", "-q", "--", "."], check=True)
    (package / "new.py").write_text("")  # a module not yet added is code the commit does not hold
    assert code_version(package)["tree_clean"] is False


def test_no_commit_outside_a_checkout_of_the_package(tmp_path):
    loose = tmp_path / "loose" / "pkg"
    loose.mkdir(parents=True)
    assert code_version(loose) == {}  # not a git checkout at all
    repo = tmp_path / "repo"
    _checkout(repo)
    nested = repo / "venv" / "site-packages" / "pkg"  # a package installed into a venv inside another checkout
    nested.mkdir(parents=True)
    assert code_version(nested) == {}


def test_a_commit_is_not_numerics():
    assert "commit" not in NUMERICS_KEYS and "tree_clean" not in NUMERICS_KEYS


def _record(commit, clean=True, scoring="fp32"):
    return {"cem_scoring": scoring, "fused_kernel": False, "cpu_capability": "AVX2", "torch": "2.14.1",
            "commit": commit, "tree_clean": clean}


def test_a_resume_on_other_code_adds_a_segment_without_the_numerics_warning(tmp_path):
    assert record_machine(tmp_path, _record("a" * 40), 0) is None
    assert record_machine(tmp_path, _record("a" * 40), 4096) is None  # same code, same numerics: one segment
    assert len(json.loads((tmp_path / "machine.json").read_text())["segments"]) == 1
    assert record_machine(tmp_path, _record("b" * 40), 8192) is None  # other code: recorded, not warned about
    segments = json.loads((tmp_path / "machine.json").read_text())["segments"]
    assert [(s["from_frame"], s["commit"][0]) for s in segments] == [(0, "a"), (8192, "b")]
    assert run_code(tmp_path) == (("a" * 40, "b" * 40), True)
    warning = record_machine(tmp_path, _record("b" * 40, clean=False, scoring="bf16"), 9000)
    assert warning and "commit" not in warning  # the numerics changed; the warning names only them
    assert run_code(tmp_path) == (("a" * 40, "b" * 40), False)
    assert run_code(tmp_path / "nothing") == ((), None)


def _machine(path, commit, clean=True):
    record = _record(commit, clean)
    if commit is None:
        record = {k: v for k, v in record.items() if k not in ("commit", "tree_clean")}
    (path / "machine.json").write_text(json.dumps({"segments": [{"from_frame": 0, **record}]}))


def test_a_table_flags_runs_without_their_code_and_curves_of_several_commits(tmp_path):
    for seed in (1, 2):
        for name in ("v", "p"):
            _fake_run(tmp_path / f"{name}{seed}", "vanilla" if name == "v" else "pal", seed, np.zeros(len(FRAMES)))
            _machine(tmp_path / f"{name}{seed}", "c" * 40)
    assert "Provenance" not in table(group_runs(scan(tmp_path).runs)["figX"], None)
    _machine(tmp_path / "p2", "d" * 40)  # one seed of one curve ran other code
    note = table(group_runs(scan(tmp_path).runs)["figX"], None).split("Provenance: ")[1]
    assert note.startswith("different commits inside one curve: pal (cccccccccc, dddddddddd)")
    _machine(tmp_path / "p2", "c" * 40, clean=False)
    note = table(group_runs(scan(tmp_path).runs)["figX"], None).split("Provenance: ")[1]
    assert note.startswith("pal seed 2: made from a checkout with uncommitted changes")
    _machine(tmp_path / "p2", None)  # machine.json from before the commit was recorded
    note = table(group_runs(scan(tmp_path).runs)["figX"], None).split("Provenance: ")[1]
    assert note.startswith("pal seed 2: no code commit or clean-tree flag")
    for name in ("v1", "v2", "p1", "p2"):
        (tmp_path / name / "machine.json").unlink()
    note = table(group_runs(scan(tmp_path).runs)["figX"], None).split("Provenance: ")[1]
    assert note.startswith("none of these 4 runs records its code commit")
