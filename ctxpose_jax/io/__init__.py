"""Model directories: checkpoints, releases, conversion of reference weights."""
