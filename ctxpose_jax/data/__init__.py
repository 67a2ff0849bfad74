"""Frames, instances and crops; dataset readers (BOP, LineMOD); augmentation."""
