"""Geometry in 3D and on the image: rotations and poses, symmetries, ICP, rendering (the bottom floor)."""
