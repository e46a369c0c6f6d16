"""Hydra configs of the ragno-pointnet plugin (``pkg://ragno_pointnet.conf``): ``encoder/pointnet.yaml``."""
