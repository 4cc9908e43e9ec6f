"""The dask engine both stages scale out on, and Slurm beneath it."""
