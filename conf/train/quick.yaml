# About two minutes on a 2-core CPU for NBV-Net on the quick dataset (~5,600 examples, ~3,800 to train on).
defaults:
  - paper
  - _self_
epochs: 12
batch_size: 32          # ~120 steps per epoch on the quick data
lr_schedule: cosine     # 12 epochs end at lr/100: the last epochs settle instead of jumping
target: soft            # the gains of every candidate, not one label: near-ties between views (most
                        # states past S_cov) are not taught as wrong
ema: 0.99              # score and keep the weights' moving average (docs/method.md: 5 of 8 seeds
                        # meet the default run's criteria with it, 4 of 8 without)
checkpoint_every: 4     # resume repeats at most 3 epochs
early_stopping: null    # 12 epochs of a cosine schedule: every one of them
dag_models: [nbvnet]    # the paper's planner; the 5-minute budget buys one network trained this long
                        # (VoxNet, FC: --config 'models=[nbvnet,voxnet]', or reproduce_paper)
dag_splits: [example]   # the object split (compared only) is trained by reproduce_paper; here the
                        # validation objects measure accuracy on unseen shapes
