"""Training of energy-regularised DQN / QR-DQN and the baselines (extra: ``train``).

Importing this package imports torch; the serving path never does.
"""

from uaq_monitor.errors import require

require("torch", "train")
require("gymnasium", "train")

from uaq_monitor.train.config import ALGORITHMS, TrainConfig  # noqa: E402
from uaq_monitor.train.trainer import TrainResult, train  # noqa: E402

__all__ = ["ALGORITHMS", "TrainConfig", "TrainResult", "train"]
