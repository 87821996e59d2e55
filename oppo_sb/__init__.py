"""oppo-sb: Offline Preference-guided Policy Optimization with a stable-baselines3 API."""

__version__ = "0.1.0"

from oppo_sb.config import OPPOConfig
from oppo_sb.data import Batch, TrajectoryDataset
from oppo_sb.errors import OPPOError
from oppo_sb.history import ContextBuffer
from oppo_sb.oppo import OPPO
from oppo_sb.preferences import PreferenceSet, scripted_preferences

__all__ = ["OPPO", "Batch", "ContextBuffer", "OPPOConfig", "OPPOError", "PreferenceSet",
           "TrajectoryDataset", "__version__", "scripted_preferences"]
