# @package _global_
# PointPillars' pillar feature net (ragno.models.pfn): each kept point decorated with its offsets
# to the pillar's mean and centre (10 inputs) -> Linear -> BatchNorm -> ReLU -> max over the pillar.
# It needs each voxel's raw points, so it sets voxel.max_group (the original: 32 points per pillar).
# Works in both networks: model=pp_all (arch=pointpillars) and model=3d_few encoder=pfn (R-AGNO-RPN).
# The builder passes grid=<the BEV grid>.
encoder:
  _target_: ragno.models.pfn.PFNEncoder
  name: pfn
  width: ${net.width}
  max_pillars: [16000, 40000]   # per sample, [training, test] (OpenPCDet's MAX_NUMBER_OF_VOXELS); null: no cap
  z_offset: -1.0                # the pillar centre's height (m)
voxel:
  max_group: 32
