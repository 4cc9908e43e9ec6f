"""A run's settings (TrainConfig) and the shapes its model is built for (Layout)."""
