"""Experiment configurations: each module's ``get_config()`` returns a TrainConfig."""
