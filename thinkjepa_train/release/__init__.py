"""The public release's checkpoints and arguments, imported into a run."""
