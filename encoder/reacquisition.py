"""Finding the enrolled person again after a lost track (issue 17 item 3): among several faces, and at a bounded
cost while nobody is there.

The paper re-adapts the model by hand when the track is lost (Sec. V.B, Fig. 9); here every face the detector
finds (encoder.landmarks) gives a start p' (Eq. 6) by the landmark fit with the person's sigma (Eq. 5), the AAM
search (Sec. IV.C) runs from each, and the caller keeps the acceptable one with the lowest residual e (Eq. 11)
under the person's texture model (Eq. 1): the enrolled person, not the largest face in view; a lost track is
taken up again only below `reacquire_threshold`, so a stranger alone in view is not tracked as the person.

A re-initialisation while the track still holds (a doubtful fit) detects on the frame downscaled to at most
`detect_pixels` (a 360 x 288 frame: a 512 x 512 frame's full detection costs about 38 ms on a 2-core guest, the
frame budget is 40 ms), as long as the face stays `face_px` tall. While the track is lost the detection is
made as cheap as that and rare (`DetectionSchedule`): on the frame downscaled so
the enrolled face would be about `face_px` tall (dlib's HOG window is 80 px), and, once nobody has been found
for `idle_after_s`, only when the picture has changed since the last look (a 32 x 32 thumbnail's mean absolute
difference) or `heartbeat_s` has passed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from common.landmark_fit import fit_landmarks

MAX_CANDIDATES = 3              # faces tried per detection, largest first


@dataclass
class DetectionSchedule:
    """When a lost tracker looks for faces, and at what scale (see the module docstring)."""

    fps: float = 25.0
    face_px: float = 120.0           # the enrolled face's height (model vertices) in the downscaled frame
    detect_pixels: float = 360 * 288  # a re-initialisation while the track holds: at most this many pixels
    small_face_px: float = 160.0     # ... and a face shorter than this gets dlib's upsampled second pass
    idle_after_s: float = 0.4        # lost this long with no face found: look only on a change or a heartbeat
    heartbeat_s: float = 0.5
    change_grey: float = 2.0         # thumbnail mean absolute difference (grey levels) that counts as a change
    lost_frames: int = 0             # consecutive lost frames
    looks: int = 0                   # detections run while lost
    skipped: int = 0                 # lost frames without one
    _since_look: int = 10 ** 9
    _thumbnail: np.ndarray | None = None

    def scale(self, face_height_px: float) -> float:
        """The downscale (<= 1) for a lost track's detection of a face about `face_height_px` tall."""
        return float(min(1.0, self.face_px / max(1.0, face_height_px)))

    def tracking_scale(self, face_height_px: float, frame_size) -> float | None:
        """The downscale (<= 1) for the re-initialisation of a track that still holds: to `detect_pixels`,
        unless that would make the face shorter than `face_px`; None for a face under `small_face_px` in a
        frame within the budget: the frame as it is, with dlib's upsampled second pass (`detect`)."""
        budget = math.sqrt(self.detect_pixels / max(1.0, float(frame_size[0]) * float(frame_size[1])))
        scale = float(min(1.0, max(budget, self.face_px / max(1.0, face_height_px))))
        return None if scale >= 1.0 and face_height_px < self.small_face_px else scale

    def found(self) -> None:
        """The track is back."""
        self.lost_frames = 0
        self._thumbnail = None

    def due(self, frame: np.ndarray) -> bool:
        """Called once per lost frame: whether to look for faces in it."""
        self.lost_frames += 1
        self._since_look += 1
        idle = self.lost_frames > max(1, int(round(self.idle_after_s * self.fps)))
        thumbnail = None
        if idle:
            thumbnail = cv2.resize(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY), (32, 32),
                                   interpolation=cv2.INTER_AREA).astype(np.float32)
            changed = self._thumbnail is None or float(np.abs(thumbnail - self._thumbnail).mean()) > self.change_grey
            if not changed and self._since_look < max(1, int(round(self.heartbeat_s * self.fps))):
                self.skipped += 1
                return False
        self._since_look = 0
        self._thumbnail = thumbnail
        self.looks += 1
        return True


def candidate_starts(faces, frame_size, shape, au_names, limit: int = MAX_CANDIDATES) -> list[np.ndarray]:
    """p' (Eq. 6) of each detected face (up to `limit`, largest first) from its 68 landmarks, sigma fixed to
    the person's (common.landmark_fit)."""
    w, h = frame_size
    return [fit_landmarks(face.points, w, h, au_names, shape.su_names, sigma=shape.sigma).params.vector()
            for face in faces[:limit]]


def reacquire_threshold(threshold: float, info: dict, margin: float) -> float:
    """The e (Eq. 11) up to which a lost track is taken up again: `margin` of the way from the enrolment's
    good fits to its wrong ones (`info`: AamTracker.threshold_info), at most the lost `threshold`. A
    stranger's face under the person's model lands near the lost threshold, the person's own well below."""
    if "e_good_max" not in info or "e_bad_p10" not in info:
        return threshold
    good, bad = float(info["e_good_max"]), float(info["e_bad_p10"])
    return min(threshold, good + margin * max(0.0, bad - good))

