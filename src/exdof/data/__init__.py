"""Datasets: the on-disk format (zarr v3 episodes; see :mod:`exdof.data.store`)."""

from exdof.data.store import ChunkReader, Dataset, DatasetError, DatasetWriter, Episode, check_dataset

__all__ = ["ChunkReader", "Dataset", "DatasetError", "DatasetWriter", "Episode", "check_dataset"]
