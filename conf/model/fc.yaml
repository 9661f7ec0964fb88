# Fully connected baseline: flatten 32^3 -> FC 1500 -> 750 -> 100 -> 50 -> 14.
_target_: nbv.models.FCNet
name: fc
dropout: 0.3
init: default
fc_init: default      # FC weights: default (PyTorch) | glorot | kaiming (nbv/models.py)
