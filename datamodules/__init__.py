"""Lightning DataModules of SPARQ (``conf/data/``)."""

from datamodules.shards import ExpandGroups, SparqDataModule, open_local_shards

__all__ = ["SparqDataModule", "ExpandGroups", "open_local_shards"]
