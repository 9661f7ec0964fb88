# Minutes on a 2-core CPU for NBV-Net and VoxNet on the quick dataset (~2,000 examples).
defaults:
  - paper
  - _self_
epochs: 25
batch_size: 32          # ~45 steps per epoch on the quick data (batch 200 gives 7: too few to learn)
checkpoint_every: 5     # resume repeats at most 4 epochs
dag_models: [nbvnet, voxnet]   # the paper's reconstruction experiment; FC (50 M parameters, most of
                               # the training time, near the class prior on this little data) is
                               # trained by reproduce_paper, or here with --config models=[...]
dag_splits: [example]   # the object split (compared only) is trained by reproduce_paper; here the
                        # validation objects measure accuracy on unseen shapes
