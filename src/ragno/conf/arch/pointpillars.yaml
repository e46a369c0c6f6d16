# The PointPillars baseline (PAPER.md "PointPillars baseline (PP_)", ragno.models.pointpillars):
# the encoder group's pillar features (encoder=pfn) scattered to BEV, the original 2D backbone
# (blocks of 1 + [3, 5, 5] 3x3 convolutions, strides 2, 2, 2, widths w, 2w, 4w, upsampled x1, x2, x4
# to 2w each; w = net.width, the original's 64 at the paper's scale) and an SSD-style head with one
# axis-aligned square anchor per class and output cell. Use it through model=pp_all / pp_few,
# which also set the anchor loss; its grid and training recipe per scale: conf/arch/scale/.
# The builder passes encoder=<the encoder>, grid=<the BEV grid>, classes=<data.classes>.
_target_: ragno.models.pointpillars.PointPillars
name: pointpillars
width: ${net.width}
layer_nums: [3, 5, 5]
layer_strides: [2, 2, 2]
upsample_strides: [1, 2, 4]
anchors:              # per class: the original prior box (w, l; the anchor side is its diagonal)
  Car: {size: [1.6, 3.9], matched: 0.6, unmatched: 0.45}         # 4.22 m
  Pedestrian: {size: [0.6, 0.8], matched: 0.5, unmatched: 0.35}  # 1.0 m
  Cyclist: {size: [0.6, 1.76], matched: 0.5, unmatched: 0.35}    # 1.86 m
pre_nms: 1000         # best anchors per sample that enter NMS (the original: 1000)
nms_iou: 0.5          # axis-aligned NMS threshold (the original: 0.5)
min_score: 0.0        # drop proposals below this score (the original: 0.05; proposals are ranked)
bn_momentum: 0.01     # every batch norm, the encoder's too (the original's; CPU scale: 0.1, conf/arch/scale/)
