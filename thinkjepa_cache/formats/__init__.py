"""File formats and configs: the pipeline TOML, video I/O, frame preprocessing, TFRecord, the LeRobot writer."""
