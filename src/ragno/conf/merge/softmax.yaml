# FPN heads merge their three scales by a per-element softmax over the scales of the values themselves.
name: softmax
op: softmax
