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
