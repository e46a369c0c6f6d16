# Per-voxel LiDAR features: the 15 NDT features (normalised) -> linear layers -> width.
# The builder passes grid=<the BEV grid>.
_target_: ragno.models.encoders.NDTEncoder
name: ndt
width: ${net.width}
layers: ${net.layers}
subcell: false    # also the voxel mean's position inside its output cell (2 more inputs; models/encoders.py)
