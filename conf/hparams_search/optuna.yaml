# @package _global_
# Hyperparameter search with the Optuna sweeper: python -m nbv.stages.train -m hparams_search=optuna
# The app returns the chosen checkpoint's score on the validation objects (train.select_metric;
# test top-1 without validation objects), which the sweeper maximises.
defaults:
  - override /hydra/sweeper: optuna

hydra:
  sweeper:
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: ${seed}
    direction: maximize
    study_name: nbv-${preset}-${model.name}
    storage: null
    n_trials: 12
    n_jobs: 1
    params:
      train.lr: tag(log, interval(1.0e-4, 3.0e-3))
      model.dropout: interval(0.0, 0.7)
      train.batch_size: choice(50, 100, 200, 400)
