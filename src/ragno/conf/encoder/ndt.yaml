# Per-voxel LiDAR features: the 15 NDT features (normalised) -> linear layers -> width.
# The builder passes grid=<the BEV grid>.
_target_: ragno.models.encoders.NDTEncoder
name: ndt
width: ${net.width}
layers: ${net.layers}
