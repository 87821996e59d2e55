"""oppo-sb: Offline Preference-guided Policy Optimization with a stable-baselines3 API."""

__version__ = "0.1.0"

from oppo_sb.config import OPPOConfig  # noqa: E402
from oppo_sb.data import Batch, TrajectoryDataset  # noqa: E402
from oppo_sb.errors import OPPOError  # noqa: E402
from oppo_sb.history import ContextBuffer  # noqa: E402
from oppo_sb.oppo import OPPO  # noqa: E402
from oppo_sb.preferences import PreferenceSet, scripted_preferences  # noqa: E402

__all__ = ["OPPO", "Batch", "ContextBuffer", "OPPOConfig", "OPPOError", "PreferenceSet",
           "TrajectoryDataset", "__version__", "scripted_preferences"]
