# Cam3D: [image features | LiDAR features] per voxel -> linear layers -> BEV grid -> BEV FPN core.
# The builder passes image_channels, lidar_channels and grid.
_target_: ragno.models.fusion.ConcatFusion
name: concat
width: ${net.width}
layers: ${net.layers}
base_stride: ${net.base_stride}
