# Minutes on a 2-core CPU for all three networks on the quick dataset.
defaults:
  - paper
  - _self_
epochs: 30
