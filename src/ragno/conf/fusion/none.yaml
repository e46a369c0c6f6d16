# A single modality reaches the BEV: net.modality=image (Cam) or lidar (3D).
_target_: ragno.models.fusion.NoFusion
name: none
modality: ${net.modality}
width: ${net.width}
layers: ${net.layers}
base_stride: ${net.base_stride}
