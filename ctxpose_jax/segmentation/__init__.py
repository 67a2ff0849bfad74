"""The segmentation stage: the segmenter as pure functions, its loss, labels and masks from its output."""
