"""Benchmarks: ``ragno bench preprocess`` (voxelisation speed on real KITTI scans)."""
