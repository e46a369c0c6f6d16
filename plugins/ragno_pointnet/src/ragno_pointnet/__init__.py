"""ragno-pointnet: an example ragno plugin adding ``encoder=pointnet`` (``PointNetEncoder``).

Install with ``pip install -e plugins/ragno_pointnet``; use with ``ragno train encoder=pointnet
voxel.max_group=32 ...`` (the encoder reads the voxels' raw points, which only ``voxel.max_group``
keeps).
"""

#: The config directory that the ``ragno.plugins`` entry point names (ragno/compose/plugins.py).
CONFIG_DIR = "pkg://ragno_pointnet.conf"
