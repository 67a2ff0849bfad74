"""Metrics (ADD(-S), MSSD, MSPD, ...) and the evaluators of poses, the predictor and segmentation."""
