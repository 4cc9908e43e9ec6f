"""The public release's cache imported into a store."""
