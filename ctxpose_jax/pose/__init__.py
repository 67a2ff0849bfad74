"""The pose stage's differentiable parts: ADD / ADD-S losses, the confidence-weighted objective, the train step."""
