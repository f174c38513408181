"""Face detection and the 68 facial landmarks (dlib HOG detector + the iBUG 300-W 68-point shape predictor).

The automatic initialisation that replaces the paper's hand fitting (Sec. VIII): the points feed
`common.landmark_fit`. Both models ship offline (dlib-bin, face-recognition-models).
"""
from __future__ import annotations

import functools
import importlib.util
import os
from dataclasses import dataclass

import numpy as np

from common.errors import InputError

# Images with a shorter side below this get a second, upsampled detection pass when the first finds
# nothing: dlib's HOG window is 80x80 pixels, so faces smaller than about that are missed at upsample 0.
SMALL_IMAGE_SIDE = 640
# The 68-point predictor's file inside the face-recognition-models distribution (its `models/` folder).
MODEL_PACKAGE = "face_recognition_models"
MODEL_FILE = "shape_predictor_68_face_landmarks.dat"


class LandmarkModelError(InputError):
    """The 68-point landmark model file is missing or unreadable."""


def predictor_path() -> str:
    """The path of the 68-point shape predictor file, found without importing face_recognition_models
    (its __init__ imports pkg_resources, which Python 3.12+ virtual environments lack): find_spec of a
    top-level package locates it without executing it. LandmarkModelError when the file is not there."""
    spec = importlib.util.find_spec(MODEL_PACKAGE)
    folders = list(spec.submodule_search_locations or ()) if spec is not None else []
    for folder in folders:
        path = os.path.join(folder, "models", MODEL_FILE)
        if os.path.isfile(path):
            return path
    where = f"not in {', '.join(os.path.join(f, 'models') for f in folders)}" if folders \
        else f"the {MODEL_PACKAGE} package is not installed"
    raise LandmarkModelError(f"the 68-point landmark model {MODEL_FILE} is missing ({where}); "
                             "install it with: pip install face-recognition-models==0.3.0")


@dataclass(frozen=True)
class DetectedFace:
    """One detected face: its box (left, top, right, bottom) in pixels, the 68 landmarks (68, 2) as
    (u, v) pixels in dlib/iBUG order (0-16 jaw, 17-26 brows, 27-35 nose, 36-47 eyes, 48-67 lips),
    and the detector's score (higher is more confident)."""

    box: tuple[int, int, int, int]
    points: np.ndarray
    score: float

    @property
    def area(self) -> int:
        left, top, right, bottom = self.box
        return max(0, right - left) * max(0, bottom - top)


@functools.lru_cache(maxsize=1)
def _models():
    """The dlib detector and shape predictor, loaded once per process (the predictor is ~100 MB)."""
    import dlib

    path = predictor_path()
    try:
        predictor = dlib.shape_predictor(path)
    except RuntimeError as e:       # a truncated or foreign file
        reason = " ".join(str(e).split())
        raise LandmarkModelError(f"cannot load the 68-point landmark model {path}: {reason}") from None
    return dlib.get_frontal_face_detector(), predictor


def _as_rgb(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"expected an RGB image (H, W, 3), got shape {image.shape}")
    return np.ascontiguousarray(image[:, :, :3], dtype=np.uint8)


class LandmarkDetector:
    """dlib's frontal HOG face detector and 68-point shape predictor, loaded once and reused.

    `upsample` is the detector's pyramid upsampling (0: faces >= ~80 px; 1: >= ~40 px, about 4x slower).
    With upsample 0, an image whose shorter side is below SMALL_IMAGE_SIDE that yields no face is tried
    once more at upsample 1, so small faces in small frames (e.g. 360x288 video) are still found.
    """

    def __init__(self, upsample: int = 0):
        self.upsample = int(upsample)
        self._detector, self._predictor = _models()

    def detect(self, image_rgb) -> list[DetectedFace]:
        """All faces in the image, largest first, each with its 68 landmarks; [] when there is none."""
        image = _as_rgb(image_rgb)
        rects, scores, _ = self._detector.run(image, self.upsample, 0.0)
        if not len(rects) and self.upsample == 0 and min(image.shape[:2]) < SMALL_IMAGE_SIDE:
            rects, scores, _ = self._detector.run(image, 1, 0.0)
        faces = []
        for rect, score in zip(rects, scores):
            box = (rect.left(), rect.top(), rect.right(), rect.bottom())
            faces.append(DetectedFace(box, self._shape(image, rect), float(score)))
        faces.sort(key=lambda f: -f.area)
        return faces

    def detect_scaled(self, image_rgb, scale: float) -> list[DetectedFace]:
        """`detect` on the image resized by `scale` (<= 1), at upsample 0 and with no second pass: a detection
        whose cost is bounded (scale^2 of a full one), for faces at least about 80 / scale pixels tall. The
        boxes are mapped back to the full image, and the landmarks are found there."""
        import cv2
        import dlib

        image = _as_rgb(image_rgb)
        scale = float(min(1.0, scale))
        small = image if scale >= 1.0 else cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        rects, scores, _ = self._detector.run(small, 0, 0.0)
        faces = []
        for rect, score in zip(rects, scores):
            box = tuple(int(round(x / scale)) for x in (rect.left(), rect.top(), rect.right(), rect.bottom()))
            faces.append(DetectedFace(box, self._shape(image, dlib.rectangle(*box)), float(score)))
        faces.sort(key=lambda f: -f.area)
        return faces

    def landmarks(self, image_rgb, box) -> np.ndarray:
        """The 68 landmarks (68, 2) for a given box (left, top, right, bottom): tracking by detection, or
        a box predicted from the previous frame's points (see `box_from_points`)."""
        import dlib

        left, top, right, bottom = (int(round(x)) for x in box)
        return self._shape(_as_rgb(image_rgb), dlib.rectangle(left, top, right, bottom))

    def _shape(self, image, rect) -> np.ndarray:
        shape = self._predictor(image, rect)
        return np.array([(p.x, p.y) for p in shape.parts()], dtype=float)


def box_from_points(points68) -> tuple[int, int, int, int]:
    """A detector-like box around 68 landmarks, for `LandmarkDetector.landmarks` on the next frame.

    dlib's HOG boxes span roughly the jaw width and from the brows to the chin; this mimics that.
    """
    p = np.asarray(points68, float)
    left, top = p.min(0)
    right, bottom = p.max(0)
    w = right - left
    top = min(top, p[17:27, 1].min()) - 0.1 * w
    return int(round(left)), int(round(top)), int(round(right)), int(round(bottom))
