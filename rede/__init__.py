"""REDE: RGB-D 6D pose estimation with differentiable outlier elimination."""
__version__ = "0.1.0"
