# PointNet over each voxel's raw points (plugin ragno-pointnet): shared MLP per point -> max over
# the voxel's points -> Linear -> width. Needs the grouped points: set voxel.max_group (e.g. 32).
# The builder passes grid=<the BEV grid>.
_target_: ragno_pointnet.encoder.PointNetEncoder
name: pointnet
width: ${net.width}
hidden: ${net.width}   # channels of the shared per-point MLP
layers: ${net.layers}  # linear layers of the shared per-point MLP
