"""fit and the one evaluation loop, with what they use: losses, device and precision, checkpoints, trackers."""
