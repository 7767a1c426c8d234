"""The model's weights: strict loading of the authors' checkpoint, synthetic weights asked for by
name, and the resumable download."""

from .download import CHECKPOINT_URL, DownloadError, default_destination, fetch_weights
from .loading import CheckpointError, check_state_dict, detect_config, load_network, read_state_dict
from .synthetic import (
    SYNTHETIC_PREFIX,
    is_synthetic,
    make_test_checkpoint,
    synthetic_config,
    synthetic_network,
    synthetic_state_dict,
)

__all__ = [
    "CHECKPOINT_URL",
    "CheckpointError",
    "SYNTHETIC_PREFIX",
    "DownloadError",
    "check_state_dict",
    "default_destination",
    "detect_config",
    "fetch_weights",
    "is_synthetic",
    "load_network",
    "make_test_checkpoint",
    "read_state_dict",
    "synthetic_config",
    "synthetic_network",
    "synthetic_state_dict",
]
