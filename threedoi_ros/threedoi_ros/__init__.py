"""threedoi_ros: the 3DOI model (Qian & Fouhey, ICCV 2023) as a pure-Python core.

Nothing in this package imports ROS; the node and message conversions live beside it.
"""

from .checkpoint import CheckpointError
from .inference.predictor import Predictor
from .inference.results import AxisPrediction, QueryResult

__all__ = ["AxisPrediction", "CheckpointError", "Predictor", "QueryResult"]
__version__ = "0.1.0"
