# ViewNet: one shared scorer for every class view, fed the grid resampled into that view's frame
# (nbv/models.py). The class views are the view sphere's, so they follow viewsphere.*.
_target_: nbv.models.ViewNet
name: viewnet
classes: ${viewsphere.classes}
n_classes: ${viewsphere.n_classes}
width: 8
hidden: 128
dropout: 0.1
init: default
fc_init: default
height: true          # the view's height (z of its direction) as an FC input; false: none
