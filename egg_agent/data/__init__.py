"""Demonstration data: one on-disk format for sim demos and real robot logs (see ``schema``)."""

from egg_agent.data.config import DataConfig, NormConfig, validate_data_config
from egg_agent.data.dataset import EggDataset, build_dataset, dataset_from_config, resolve_sources
from egg_agent.data.real_log import export_real_log_format, read_real_log
from egg_agent.data.writer import EpisodeWriter, read_meta

__all__ = [
    "DataConfig",
    "NormConfig",
    "validate_data_config",
    "EggDataset",
    "build_dataset",
    "dataset_from_config",
    "resolve_sources",
    "export_real_log_format",
    "read_real_log",
    "EpisodeWriter",
    "read_meta",
]
