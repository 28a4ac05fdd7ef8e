# @package _global_
# The project's tuning recipe: Hydra's Optuna sweeper (TPE) over the lean recipe's continuous knobs, each trial a
# short Reacher run whose evaluation curve's mean (its AUC, eval.objective=auc) it maximises. Install the extra first:
#   .venv/bin/pip install -e ".[tune]" -c constraints.txt
#   .venv/bin/python run.py -m tune=lean hydra/launcher=joblib threads=1       # 16 trials, two at a time
#   .venv/bin/python run.py -m tune=lean hydra.sweeper.n_trials=32 env=hopper  # any key, any env
# The trials land in multirun/tune_lean/<trial's values>/; the best values in multirun/tune_lean/optimization_results.yaml.
# A trial's score is one seed's curve at a fifth of the budget: confirm a winner at the full budget on three seeds
# before adopting it (docs/learning.md).
defaults:
  - override /recipe: lean            # the knobs below are the lean recipe's
  - override /hydra/sweeper: optuna   # Optuna's TPE sampler in place of Hydra's grid
experiment_name: tune_lean  # the sweep's directory: multirun/tune_lean
variant_name: lean          # the curve the trials draw
total_frames: 60000         # per trial: where the tuned recipes first reach a return of 18 on Reacher
eval:
  final_episodes: 0         # no final evaluation: the trial's score is its curve's
  objective: auc            # the mean of its 10-episode evaluations (the last alone has a standard error of ~3 on Reacher)
hydra:
  sweeper:                  # Optuna's (hydra-optuna-sweeper)
    direction: maximize     # the trial's return
    study_name: tune_lean   # Optuna's name of the study
    n_trials: 16            # trials in all
    n_jobs: 2               # trials launched together (hydra/launcher=joblib runs them side by side)
    sampler:
      seed: 0               # the same trials again for the same command
    params:                 # what it searches, and where
      search.local_std: interval(0.02, 0.5)      # the target search's local step (half-widths)
      search.local_samples: range(2, 16)         # its local candidates
      search.uniform_samples: range(1, 8)        # its uniform candidates
      optim.lr: tag(log, interval(1e-4, 3e-3))   # the critic's learning rate, on a log scale
