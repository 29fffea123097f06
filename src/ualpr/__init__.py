"""ualpr: uncertainty-aware lidar place recognition, toolkit and benchmark."""

__version__ = "0.1.0"
