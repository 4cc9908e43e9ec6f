"""A trained run opened for use (Run), and drawing its samples."""
