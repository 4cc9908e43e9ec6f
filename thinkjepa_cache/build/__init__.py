"""The build: decoding a sample, running the encoders, writing shards; on a cluster, on new clips, on observations."""
