# NBV-Net as the paper's text writes it: C(10,3,2)-P(2)-C(12,3,2)-P(2)-C(8,3,2)-P(2); the last pool
# sees a 1^3 map and uses ceil_mode (identity), flatten 8.
_target_: nbv.models.NBVNet
name: nbvnet_stride2
stride: 2
dropout: 0.3
conv_dropout: true
init: trunc_normal
fc_init: default      # FC weights: default (PyTorch) | glorot | kaiming (nbv/models.py)
