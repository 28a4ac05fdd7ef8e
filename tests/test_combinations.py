"""Every combination of replay, loss and exploration with agent=qtopt runs end to end (tiny budget)."""
import csv
import itertools
import math

import pytest
from hydra import compose, initialize_config_dir

from qtopt_torchrl.errors import ConfigError
from qtopt_torchrl.trainer import Trainer

from test_end_to_end import ROOT, TINY

REPLAYS = ["replay=uniform", "replay=per replay.prioritize=data", "replay=per replay.prioritize=training",
           "replay=per replay.prioritize=both"]
LOSSES = ["loss=huber", "loss=mse", "loss=pal"]
EXPLORATIONS = ["exploration=epsilon", "exploration=noisy"]


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize(
    "replay, loss, exploration",
    [c for c in itertools.product(REPLAYS, LOSSES, EXPLORATIONS) if not ("per" in c[0] and c[1] == "loss=pal")],
)
def test_combination_runs(tmp_path, replay, loss, exploration):
    overrides = [*TINY, "total_frames=450", "logging.tensorboard=false", *replay.split(), loss, exploration]
    Trainer(_compose(*overrides), tmp_path).train()
    with open(tmp_path / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["frames"]) == 450 and int(rows[-1]["updates"]) == 2 * 8
    assert all(math.isfinite(float(r["return_mean"])) for r in rows)


def test_pal_with_per_is_refused_with_one_line():
    with pytest.raises(ConfigError, match="corrects for prioritization twice") as err:
        Trainer(_compose(*TINY, "replay=per", "loss=pal"), "/tmp/unused")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("agent", ["q2r_opt", "q2f_opt"])
@pytest.mark.parametrize(
    "extensions",
    ["replay=uniform loss=huber exploration=epsilon", "replay=per loss=huber exploration=noisy",
     "replay=per replay.prioritize=both loss=huber exploration=epsilon", "replay=uniform loss=pal exploration=noisy"],
)
def test_distributional_agents_run_with_the_extensions(tmp_path, agent, extensions):
    overrides = [*TINY, "total_frames=450", "logging.tensorboard=false", f"agent={agent}", *extensions.split(),
                 "agent.hidden_sizes=[32,32]"]
    if agent == "q2r_opt":
        overrides.append("agent.num_quantiles=16")
    else:
        overrides += ["agent.num_taus=8", "agent.num_target_taus=8", "agent.num_scoring_taus=4"]
    Trainer(_compose(*overrides), tmp_path).train()
    with open(tmp_path / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["updates"]) == 16 and all(math.isfinite(float(r["return_mean"])) for r in rows)
