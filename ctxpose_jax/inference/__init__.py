"""Poses of the known objects in an RGB-D frame: the Predictor."""
