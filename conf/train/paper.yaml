# The paper's training settings (section 5.2).
defaults:     # the types of these options: nbv/schema.py (Hydra checks them as it composes)
  - /schema/train@_here_
  - _self_
optimizer: adam
lr: 1.0e-3
lr_schedule: constant   # constant (the paper) | cosine: half cosine from lr to lr/100 over the epochs
weight_decay: 0.0
batch_size: 200
epochs: 500
target: hard            # hard: cross-entropy on the oracle label (the paper) | soft: on a
                        # distribution over the valid candidates from their gains (docs/method.md)
ema: null               # null: evaluate and keep the trained weights (the paper) | a decay in (0, 1):
                        # their moving average over the optimizer steps (nbv/learn/averaging.py)
soft_temperature: 0.25  # soft: temperature relative to the best gain (q ~ exp(g / (T g*)))
soft_candidates: valid  # soft: over the oracle's valid candidates (overlap and keypoint constraints
                        # met) | all: over every candidate by its gain alone (as oracle_free chooses)
                        # | teacher: over the unvisited ones by the values of oracle.teacher
example_weight: uniform # uniform: every example weighs 1 in the loss (the paper) | stake: its best
                        # candidate's value less its candidates' mean, over the mean of the
                        # examples at its iteration (nbv/learn/dataset.py: stake_weights)
dag_models: [nbvnet, voxnet, fc]  # the networks the Snakemake DAG trains and evaluates
dag_splits: [example, object]  # the splits the Snakemake DAG trains every network on
dag_seeds: null         # null: the DAG trains each network once (the top-level seed) | a list of
                        # seeds, e.g. [0,1,2]: once per seed (train/<split>/<model>/seed<S>/), and
                        # the evaluation plans with their ensemble (mean log-softmax) as <model>
split: example          # example: 80/20 of examples (the paper) | object: whole objects held out
test_fraction: 0.2
test_objects: null      # object split: explicit list of held-out objects, else ~test_fraction of them
val_fraction: 0.15      # whole objects kept out of training and testing, to choose the checkpoint
val_objects: null       # (and a sweep's hyperparameters) on unseen shapes (0.15: 2 of 14 paper
                        # objects, 4 of the quick preset's 24); 0 / null: choose on the test set
select_metric: gain     # validation objects choose by gain share (mean min(1, g(pred) / g(label))),
                        # acc (top-1) or coverage (the network's own fixed-budget episodes on them,
                        # eval.n_episodes each: mean coverage after select_views next-best views);
                        # without validation objects: test top-1 (the paper)
select_views: [3, 5]    # coverage: the next-best-view counts averaged
val_meshes: null        # coverage: folder of <object>/mesh.ply + surface.npz (null: the dataset's
                        # preset folder, <io.index>/../../objects)
select_objects: null    # coverage: more whole objects, outside the dataset (neither trained on nor
                        # tested, never the held-out evaluation objects), whose episodes join the
                        # validation objects' (their meshes in val_meshes' folder); with
                        # val_fraction=0 they alone choose and every dataset object trains
split_seed: 0           # fixed split, independent of the training seed
seed: null              # the training's own seed (initial weights, batch order, dropout); null: the
                        # top-level `seed`, which the data stages read too. Another train.seed trains
                        # again on the same dataset (the DAG keeps its data stages)
dagger_at: null         # epochs after which the network's own fixed-budget rollouts on the training
                        # instances, labelled by the oracle, join the training set (DAgger; e.g.
                        # [4, 7]; nbv/learn/dagger.py); null: the oracle's states alone (the paper)
dagger_budget: 5        # DAgger: next-best views per rollout (the states after the first budget-1)
dagger_starts: null     # DAgger: initial views per training instance that roll out, spread along the
                        # spiral (null: all of them)
dagger_data: null       # DAgger: folder with renders/ and objects/ (null: <io.index>/../..)
init_from: null         # a training checkpoint (best.pt, last.pt, nbv/data/nbvnet.pt) of the same
                        # network whose weights start the training (warm start, fine-tuning);
                        # null: the model's own initialisation (the paper)
early_stopping: 25      # patience: stop after this many epochs without a better selection metric
                        # (select_metric on the validation objects; null: off), epochs the cap
precision: fp32         # fp32 | bf16 (autocast + oneDNN bf16 matmul/conv; check it stays equivalent)
fused_adam: true        # fused Adam kernel (same update, one pass over the parameters)
device: auto            # auto: CUDA when present, else CPU
threads: null           # CPU threads (null: the cores this process may use, at most 16)
checkpoint_every: 1     # write last.pt every N epochs
progress: true          # tqdm bar per epoch
eval_batch_size: 1000
log_model: true         # mlflow.pytorch.log_model + registry at the end
resume: true            # continue from io.out/last.pt when it exists
stop_after: null        # stop (as if interrupted) after this epoch; for tests
