# FPN heads merge their three scales by element-wise max.
name: max
op: max
