"""Episode-level alarms from per-state decisions.

A per-state detector calibrated at 95% TPR flags about 5% of in-distribution states; over a
long episode that is many false alarms, and temporally correlated shifts are easy to miss
state by state (Nasvytis et al., 2024). ``WindowAlarm`` raises an alarm when at least
``min_ood`` of the last ``window`` decisions were OOD.
"""

from __future__ import annotations

from collections import deque


class WindowAlarm:
    """``update(is_ood) -> alarm``: True when >= ``min_ood`` of the last ``window`` were OOD."""

    def __init__(self, window: int = 5, min_ood: int = 3) -> None:
        if not 1 <= min_ood <= window:
            raise ValueError(f"need 1 <= min_ood <= window, got min_ood={min_ood}, window={window}")
        self.window = window
        self.min_ood = min_ood
        self._recent: deque[bool] = deque(maxlen=window)
        self._n = 0

    def reset(self) -> None:
        self._recent.clear()
        self._n = 0

    def update(self, is_ood: bool) -> bool:
        if len(self._recent) == self.window and self._recent[0]:
            self._n -= 1
        self._recent.append(bool(is_ood))
        self._n += bool(is_ood)
        return self._n >= self.min_ood
