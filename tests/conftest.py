import os
import random
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# Tests share 2 cores with each other's subprocesses: passive OpenMP waits avoid spin contention.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@pytest.fixture(autouse=True)
def _seed():
    # (numpy too: TorchRL's prioritized sampler draws from np.random, and a statistical PER test failed
    # about one run in twenty on whatever state earlier tests had left)
    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)


# Files whose tests train agents (subprocess runs of run.py, Ray, sweeps, checkpoints and resumes): `make test-fast`
# (pytest -m "not slow") leaves them out for a quick check while developing; `make test` and CI run everything.
SLOW_FILES = {
    "test_analysis.py", "test_baseline_sac.py", "test_datasets.py", "test_diagnose.py", "test_distributed.py",
    "test_end_to_end.py", "test_envs.py", "test_evaluate.py", "test_faults.py", "test_learning.py", "test_loggers.py",
    "test_resume.py", "test_sweeps.py", "test_video.py",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in SLOW_FILES:
            item.add_marker(pytest.mark.slow)
