"""Datasets: a generic sharded writer/reader (`shards`) and the generation jobs built on it (`grasp_data`)."""

from msmem_jax.data.shards import ShardJob
from msmem_jax.data.shards import ShardedDataset
from msmem_jax.data.shards import read_manifest
from msmem_jax.data.shards import write_shards
