# NBV-Net as the authors' released code builds it: stride-1 convolutions, flatten 8*4^3 = 512.
_target_: nbv.models.NBVNet
name: nbvnet
stride: 1
dropout: 0.3          # drop probability; the paper's 0.7 read as TensorFlow keep_prob (1 - 0.7)
conv_dropout: true    # dropout after the last conv block too (the paper's text)
init: trunc_normal    # conv weights ~ N(0, 0.1^2) truncated at 2 sigma (paper); or `default`
fc_init: default      # FC weights: default (PyTorch) | glorot (TensorFlow's dense default) | kaiming
