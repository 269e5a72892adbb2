"""Lightning DataModules of SPARQ (``conf/data/``)."""

from datamodules.shards import ExpandGroups, ReadShards, SparqDataModule, TrainLoader, TrainStream

__all__ = ["SparqDataModule", "ExpandGroups", "ReadShards", "TrainLoader", "TrainStream"]
