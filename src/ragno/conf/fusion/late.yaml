# Later fusion (the paper's discussion): image and LiDAR features each through their own BEV FPN
# core, the two pyramids merged per scale before the heads.
_target_: ragno.models.fusion.LateFusion
name: late
width: ${net.width}
layers: ${net.layers}
base_stride: ${net.base_stride}
