"""Training: the train loop and experiment configs."""
