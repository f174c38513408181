"""The recent level of the tracker's residual e (Eq. 11, paper Sec. IV.C) and what a jump above it means.

A fit whose e jumps far above its recent level while staying under the lost threshold has either slid off the
face - the detector is asked, and its fit competes (encoder.tracker) - or the face is partly hidden (a hand
over the mouth, issue 17 item 3): then the detector finds nothing better, the search's pose is kept, and the
AUs (alpha of Eq. 2), which the occluder would drag, are held at the last good frame's; the held frames' e
stays out of the level, so the hold lasts as long as the occlusion, up to `hold_frames`.
"""
from __future__ import annotations

import collections
import statistics

import numpy as np


class ResidualLevel:
    """The last `size` accepted residuals: `suspect(e)`, `add(e)`, `hold(params, last_good)`, `restart()`."""

    def __init__(self, ratio: float, floor: float, hold_frames: int, size: int = 10):
        self.ratio, self.floor, self.hold_frames = float(ratio), float(floor), int(hold_frames)
        self.recent: collections.deque = collections.deque(maxlen=size)
        self.held = 0                     # consecutive held frames
        self.holds = 0                    # held frames in all

    def suspect(self, e: float, threshold: float, e_good_median: float = 0.0) -> bool:
        """e far above its recent median (`ratio` times; and above `floor` x the lost `threshold`)."""
        if self.ratio <= 0 or len(self.recent) < 5 or e <= self.floor * threshold:
            return False
        return e > self.ratio * max(statistics.median(self.recent), e_good_median)   # (numpy's costs 0.1 ms here)

    def add(self, e: float) -> None:
        """An accepted fit's e joins the level; a hold ends."""
        self.recent.append(float(e))
        self.held = 0

    def hold(self, params: np.ndarray, last_good: np.ndarray | None) -> np.ndarray | None:
        """A suspect fit the detector could not better: its pose with the AUs of `last_good`, or None when
        holding is off or has lasted `hold_frames` (the fit is then taken as it is)."""
        if last_good is None or self.held >= self.hold_frames:
            return None
        self.held += 1
        self.holds += 1
        return np.concatenate([params[:6], last_good[6:]])

    def restart(self) -> None:
        """A new stretch of track (re-acquired, or the texture model learnt again): the old level says nothing."""
        self.recent.clear()
        self.held = 0
