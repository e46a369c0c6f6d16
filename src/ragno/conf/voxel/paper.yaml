# PAPER.md "Frames and grid": x in [0, 50), y in [-25, 25), 0.0625 m cells (800 x 800),
# output maps at stride 4 (0.25 m, 200 x 200).
_target_: ragno.data.voxelize.Voxelizer
x_range: [0.0, 50.0]
y_range: [-25.0, 25.0]
cell: 0.0625
out_stride: 4
max_group: null   # raw points kept per voxel for point-based encoders (PFN: 32)
