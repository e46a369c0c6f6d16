"""ragno: R-AGNO-RPN LiDAR-camera region proposals in pure PyTorch."""

__version__ = "0.1.0"
