# VoxNet (Maturana & Scherer 2015): C(32,5,2)-LReLU-D(0.2)-C(32,3,1)-LReLU-P(2)-D(0.3)-FC128-D(0.4)-FC14
_target_: nbv.models.VoxNet
name: voxnet
dropout: [0.2, 0.3, 0.4]
init: trunc_normal
fc_init: default      # FC weights: default (PyTorch) | glorot | kaiming (nbv/models.py)
