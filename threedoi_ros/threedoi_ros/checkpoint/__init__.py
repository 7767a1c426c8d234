"""The model's weights: strict loading of the authors' checkpoint, synthetic weights asked for by
name, and the resumable download."""

from .download import CHECKPOINT_URL, DownloadError, default_destination, fetch_weights
from .loading import CheckpointError, check_state_dict, detect_config, load_network, read_state_dict
from .synthetic import make_test_checkpoint, synthetic_state_dict

__all__ = [
    "CHECKPOINT_URL",
    "CheckpointError",
    "DownloadError",
    "check_state_dict",
    "default_destination",
    "detect_config",
    "fetch_weights",
    "load_network",
    "make_test_checkpoint",
    "read_state_dict",
    "synthetic_state_dict",
]
