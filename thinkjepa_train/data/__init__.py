"""Store -> batches, and synthetic stores in the real format."""
