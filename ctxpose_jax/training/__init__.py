"""The training loops of the pose networks and the segmenter, the refiner's curriculum, reports."""
