"""Analysis-by-synthesis (paper Sec. II.A, Fig. 1): the encoder's copy of the decoder, and what it acts on.

Renders exactly what the decoder will show - dequantised parameters, the texture after its compression,
the scene around the face (encoder.scene_capture), the common Renderer - and compares it with the source frame
over the face region a viewer sees (the filled outline of the model, mouth opening and eyes included:
common.quality.outline_mask): PSNR, SSIM, residual energy; and now and then over the whole frame
(`compare_frame`, the scene's check).
The QualityLoop turns that residual into actions: re-initialise the tracker, or refresh the texture.

How the loop decides (per frame, after the frame is published):
  * threshold: learnt at enrolment from the residual PSNR of the enrolment frames (their final fits,
    quantised, rendered with the decoded texture): `T = mean - max(k * std, min_margin_db)` with k = 3 and
    min_margin_db = 3 dB (a floor, because a one-second window has a small spread - the texture was cut
    from one of those frames). A replayed parameter file, which has no enrolment, learns T from its first
    second of frames instead; no action is taken before T exists.
  * fit good: the tracker's own AAM residual e (Eq. 11, photometrically normalised, so blind to a global
    lighting change) is at most `e_good_max + fit_margin * (e_bad_p10 - e_good_max)` (the tracker's
    enrolment figures: worst out-of-sample good fit, 10th percentile of deliberately wrong fits), with
    fit_margin = 0.1, i.e. a tenth of the way from good to wrong; without tracker figures (a replay) the
    fit counts as good.
  * PSNR < T and the fit is not good -> re-initialise the tracker on the next frame (detector + fit + AAM
    search, the tracker's recovery path), at most once per `reinit_cooldown` frames (one second). A
    re-initialisation that did not help - the next fit's e not at least REINIT_HELPED (10 %) lower - doubles
    that wait, up to REINIT_BACKOFF times; one that helped, or a picture back at T, brings it back to a second.
    The face that stays far from its enrolled look (a long call's light and expressions) is then not searched
    for again every second for nothing: each search is a detection, ~30 ms of the frame loop, a latency spike
    (franck.mp4's 200 s: 43 of them, most of the frames over 20 ms of latency).
  * PSNR < T while the fit is good for `refresh_after` consecutive frames (N = 10, 0.4 s at 25 fps): the
    model fits but the texture no longer matches (lighting) -> a texture refresh when enabled
    (`--texture-refresh`), at most once per `refresh_cooldown` frames (two seconds); otherwise counted.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from common.appearance import DrawnTexture
from common.projection import FaceShape
from common.fused_quality import box_figures, prepare as prepare_figures
from common.quality import SSIM_RADIUS, outline_mask, psnr, psnr_from_mse, residual_energy, ssim_scale
from common.renderer import Renderer, grown_box


def ssim_margin(scale: int = 1) -> int:
    """Pixels kept around the face's box for SSIM's 11 x 11 window (radius 5) at 1/`scale` size."""
    return (SSIM_RADIUS + 1) * int(scale)


SSIM_MARGIN = ssim_margin(1)

DEFAULT_K = 3.0
DEFAULT_MIN_MARGIN_DB = 3.0
DEFAULT_FIT_MARGIN = 0.1
DEFAULT_REFRESH_AFTER = 10
REINIT_HELPED = 0.1           # a re-initialisation helped when the next fit's e is this fraction lower, at least
REINIT_BACKOFF = 8            # ... else the wait before the next one doubles, up to this many times the first


@dataclass(frozen=True)
class SynthesisResidual:
    """How far the decoder's picture of one frame is from the source, over the rendered face mask."""

    psnr_db: float
    ssim: float
    energy: float          # mean squared error per masked pixel and channel
    face_pixels: int       # size of the mask compared (0 when the face is off the image)

    @property
    def valid(self) -> bool:
        return self.face_pixels > 0


NO_FACE = SynthesisResidual(0.0, 0.0, math.inf, 0)


def mask_box(mask: np.ndarray, margin: int = SSIM_MARGIN, align: int = 1) -> tuple[slice, slice] | None:
    """The bounding box of `mask` grown by `margin` pixels and clipped to the image, its top-left corner
    moved back onto a multiple of `align`, as (rows, cols) slices; None when the mask is empty. PSNR over
    the mask is the same on this crop, and so is SSIM at scale `align` (every window centred on a mask
    pixel lies inside the crop, or meets the image border where the reflection is the same)."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return grown_box(int(rows[0]), int(cols[0]), int(rows[-1]), int(cols[-1]), mask.shape, margin, align)


def face_residual(source_rgb: np.ndarray, rendered: np.ndarray, mask: np.ndarray,
                  min_face_pixels: int = 1, scale: int | None = None) -> SynthesisResidual:
    """PSNR, SSIM and residual energy of `rendered` against `source_rgb` (RGB uint8) over `mask`, measured on
    the mask's bounding box, which gives the full-frame figures (`common.quality`) at a fraction of the cost.
    SSIM at `scale` (default: `ssim_scale` of the frame, as the encoder's analysis-by-synthesis measures it)."""
    h, w = mask.shape
    f = ssim_scale(w, h) if scale is None else int(scale)
    box = mask_box(mask, ssim_margin(f), f)
    if box is None:
        return NO_FACE
    return _residual(source_rgb, box, rendered[box], mask[box], min_face_pixels, f)


def _residual(source_rgb, box, rendered_crop, mask_crop, min_face_pixels: int, scale: int) -> SynthesisResidual:
    """The figures of the box `box` of the source frame against the rendered crop over its mask, in one
    compiled pass (common.fused_quality: the same values as common.quality's residual_energy and ssim)."""
    sse, n, s = box_figures(source_rgb, box, rendered_crop, mask_crop, scale)
    if n < max(1, min_face_pixels):
        return NO_FACE
    mse = sse / (3 * n)
    return SynthesisResidual(psnr_from_mse(mse), s, mse, n)


class AnalysisBySynthesis:
    """Owns a Renderer at the source size with the decoder's texture (the one-time texture, or the appearance
    model's at each frame's coefficients: common.appearance.DrawnTexture); `compare(frame, p)` per frame.

    A Renderer belongs to the thread that made it, so make this object in the thread that calls compare().
    """

    def __init__(self, width: int, height: int, shape: FaceShape, decoded_texture: np.ndarray,
                 min_face_pixels: int = 64):
        self.width, self.height = int(width), int(height)
        self.shape = shape
        self.min_face_pixels = int(min_face_pixels)
        self.ssim_scale = ssim_scale(self.width, self.height)
        prepare_figures()                  # compiled before the first frame, not during it
        self.renderer = Renderer(self.width, self.height, shape.model)
        self.texture = DrawnTexture(self.renderer)
        self.texture.set_texture(decoded_texture)
        self.outline = shape.model.used_vertices()      # the vertices whose outline is the face region
        self.scene_mesh = None

    def set_texture(self, decoded_texture: np.ndarray) -> None:
        """A texture refresh: the decoder will use this texture from now on."""
        self.texture.set_texture(decoded_texture)

    def set_appearance(self, model) -> None:
        """The appearance model (common.appearance) the decoder draws with from now on; None: the texture."""
        self.texture.set_appearance(model)

    def set_scene(self, decoded_scene: np.ndarray, mesh) -> None:
        """The scene the decoder draws behind the face from now on (its decoded image and its mesh)."""
        self.renderer.set_scene(decoded_scene, mesh)
        self.scene_mesh = mesh

    def mse_with(self, texture: np.ndarray, source_rgb: np.ndarray, params) -> float:
        """The mean squared error over the face region of the frame drawn for `params` with `texture` (RGB uint8
        in the current texture convention) instead of the decoder's: what a candidate texture would give
        (encoder.appearance_capture). The scene behind the face's feathered edge is drawn at rest (no scene
        motion), as the learning's own process draws it. The decoder's texture is drawn again afterwards."""
        self.renderer.set_texture(texture)
        self.renderer.scene_motion = None
        try:
            vertices, depth = self.shape.project_with_depth(params, self.width, self.height)
            region = self.renderer.render_region_rgba(vertices, depth)
        finally:
            self.texture.restore()
        if region is None:
            return math.nan
        rgba, (rows, cols) = region
        mask = outline_mask(vertices, self.outline, rgba.shape[:2], (cols.start, rows.start))
        if not mask.any():
            return math.nan
        return residual_energy(rgba[..., :3], source_rgb[rows, cols], mask)

    def synthesise(self, params, appearance=None, scene_motion=None) -> tuple[np.ndarray, np.ndarray]:
        """The decoder's whole frame for dequantised `params` (vector or FaceParams), appearance coefficients and
        scene motion: (RGB frame, the face region: the model's filled outline)."""
        _, frame, face = self._draw(params, appearance, scene_motion)
        return frame, face

    def _draw(self, params, appearance=None, scene_motion=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(projected vertices, the decoder's whole frame, the face region) for `params`."""
        self.texture.use(appearance)
        self.renderer.scene_motion = scene_motion
        vertices, depth = self.shape.project_with_depth(params, self.width, self.height)
        frame, _ = self.renderer.render(vertices, depth)
        return vertices, frame, outline_mask(vertices, self.outline, (self.height, self.width))

    def compare(self, source_rgb: np.ndarray, params, appearance=None, scene_motion=None) -> SynthesisResidual:
        """Render `params` and measure the residual against `source_rgb` over the face region (the model's
        filled outline). Only the face's box (plus SSIM's window margin) is drawn and read back: its pixels are
        the decoder's (Renderer.render_region_rgba), and the residual over the region is that of the whole
        frame."""
        self.texture.use(appearance)
        self.renderer.scene_motion = scene_motion
        vertices, depth = self.shape.project_with_depth(params, self.width, self.height)
        f = self.ssim_scale
        region = self.renderer.render_region_rgba(vertices, depth, ssim_margin(f), align=f)
        if region is None:
            return NO_FACE
        rgba, box = region
        rows, cols = box
        mask = outline_mask(vertices, self.outline, rgba.shape[:2], (cols.start, rows.start))
        return _residual(source_rgb, box, rgba, mask, self.min_face_pixels, f)

    def compare_frame(self, source_rgb: np.ndarray, params, appearance=None, scene_motion=None) -> FrameResidual:
        """The whole frame the decoder draws for `params` against `source_rgb`: PSNR over the frame and outside
        the face's outline (the scene's part), how many of the scene mesh's triangles the face's motion has
        folded over, and the face region's residual - `compare`'s figures, from the same render: a frame whose
        whole picture is checked is drawn once (the face's box holds the mask and SSIM's margin, and its
        pixels are the full render's, so the figures are the same)."""
        vertices, frame, face = self._draw(params, appearance, scene_motion)
        folded = self.scene_mesh.folded(vertices) if self.scene_mesh is not None else 0
        region = face_residual(source_rgb, frame, face, self.min_face_pixels, self.ssim_scale)
        return FrameResidual(psnr(source_rgb, frame), psnr(source_rgb, frame, ~face), folded, face, region)

    def close(self) -> None:
        self.renderer.release()


@dataclass(frozen=True)
class FrameResidual:
    """The whole decoded frame against the source: PSNR over the frame, outside the face, folded scene triangles,
    the face's region (its filled outline) in it, and the residual over that region."""

    psnr_db: float
    background_psnr_db: float
    folded: int
    face: np.ndarray
    face_residual: SynthesisResidual = NO_FACE     # over the face region (`compare`'s figures)


# --------------------------------------------------------------------------------------- acting on it

@dataclass(frozen=True)
class ResidualThreshold:
    """The residual PSNR below which the decoder's picture is judged wrong, learnt from enrolment frames."""

    psnr_db: float
    mean_db: float
    std_db: float
    frames: int
    k: float = DEFAULT_K
    min_margin_db: float = DEFAULT_MIN_MARGIN_DB

    @classmethod
    def learn(cls, psnrs, k: float = DEFAULT_K, min_margin_db: float = DEFAULT_MIN_MARGIN_DB) -> "ResidualThreshold":
        """T = mean - max(k * std, min_margin_db) over the finite, measured (> 0) PSNRs."""
        v = np.asarray([x for x in psnrs if x is not None and math.isfinite(x) and x > 0], float)
        if v.size == 0:
            raise ValueError("no measured residual to learn a threshold from")
        mean, std = float(v.mean()), float(v.std())
        return cls(mean - max(k * std, min_margin_db), mean, std, int(v.size), float(k), float(min_margin_db))

    def as_dict(self) -> dict:
        return {"psnr_db": self.psnr_db, "mean_db": self.mean_db, "std_db": self.std_db, "frames": self.frames,
                "k": self.k, "min_margin_db": self.min_margin_db}


def good_fit_error(threshold_info: dict | None, fit_margin: float = DEFAULT_FIT_MARGIN) -> float:
    """The AAM residual e up to which a fit counts as good, from the tracker's enrolment figures
    (`AamTracker.threshold_info`); inf (every fit good) when they are missing."""
    info = threshold_info or {}
    good, bad = info.get("e_good_max"), info.get("e_bad_p10")
    if good is None or bad is None or not (math.isfinite(good) and math.isfinite(bad)):
        return math.inf
    return float(good) + fit_margin * max(0.0, float(bad) - float(good))


class Verdict(enum.Enum):
    """What the QualityLoop makes of one frame's residual (see the module docstring)."""

    OK = "ok"                        # at or above the threshold, or not measured
    BELOW = "below"                  # below it, no action
    REINITIALISE = "reinitialise"    # below it with a poor fit: re-initialise the tracker on the next frame
    REFRESH = "refresh"              # below it with a good fit for a while: send a new texture


@dataclass
class QualityLoop:
    """Per-frame decisions from the analysis-by-synthesis residual (see the module docstring).

    `observe(psnr_db, error, lost)` -> a Verdict: OK (at or above T, or not measured), BELOW (below T, no
    action), REINITIALISE or REFRESH. `learn_frames` > 0 with no threshold: T is learnt from that many first frames."""

    threshold: ResidualThreshold | None = None
    good_error: float = math.inf
    texture_refresh: bool = False
    refresh_after: int = DEFAULT_REFRESH_AFTER
    reinit_cooldown: int = 25
    refresh_cooldown: int = 50
    learn_frames: int = 0
    can_reinitialise: bool = True
    # counters
    frames: int = 0
    below: int = 0
    reinitialisations: int = 0
    refreshes: int = 0
    mismatch_frames: int = 0          # below T with a good fit (texture mismatch), refreshed or not
    futile_reinitialisations: int = 0     # re-initialisations the next fit did not better
    _run: int = 0
    _since_reinit: int = 10 ** 9
    _since_refresh: int = 10 ** 9
    _wait: int = 0                    # the frames due before the next re-initialisation (reinit_cooldown, doubled)
    _reinit_error: float | None = None    # e that the last re-initialisation was asked at, until its fit is seen
    _learning: list = field(default_factory=list)

    def __post_init__(self):
        self._wait = self.reinit_cooldown

    @classmethod
    def for_session(cls, fps: float, enrolment_psnrs=None, threshold_info=None, texture_refresh: bool = False,
                    can_reinitialise: bool = True) -> "QualityLoop":
        """A loop for a session at `fps`: T from `enrolment_psnrs` when given (else learnt from the first
        second of frames), the good-fit bound from the tracker's `threshold_info`."""
        second = max(1, int(round(fps)))
        threshold = None
        if enrolment_psnrs is not None:
            try:
                threshold = ResidualThreshold.learn(enrolment_psnrs)
            except ValueError:
                threshold = None
        return cls(threshold, good_fit_error(threshold_info), bool(texture_refresh),
                   reinit_cooldown=second, refresh_cooldown=2 * second,
                   learn_frames=0 if threshold is not None else second, can_reinitialise=can_reinitialise)

    @property
    def knows_fits(self) -> bool:
        """Whether the good-fit bound comes from the tracker's figures (else every fit counts as good)."""
        return math.isfinite(self.good_error)

    def learn_fits(self, threshold_info: dict | None) -> None:
        """The good-fit bound from the tracker's enrolment figures, once they exist."""
        self.good_error = good_fit_error(threshold_info)

    def observe(self, psnr_db: float, error: float = math.nan, lost: bool = False) -> Verdict:
        self.frames += 1
        self._since_reinit += 1
        self._since_refresh += 1
        measured = psnr_db is not None and math.isfinite(psnr_db) and psnr_db > 0
        if lost or not measured:
            self._run = 0
            return Verdict.OK
        if self._reinit_error is not None and math.isfinite(error):      # the fit after a re-initialisation
            helped = error <= (1.0 - REINIT_HELPED) * self._reinit_error
            self._wait = self.reinit_cooldown if helped else min(2 * self._wait, REINIT_BACKOFF * self.reinit_cooldown)
            self.futile_reinitialisations += not helped
            self._reinit_error = None
        if self.threshold is None:
            if self.learn_frames > 0:
                self._learning.append(float(psnr_db))
                if len(self._learning) >= self.learn_frames:
                    self.threshold = ResidualThreshold.learn(self._learning)
            return Verdict.OK
        if psnr_db >= self.threshold.psnr_db:
            self._run = 0
            self._wait = self.reinit_cooldown
            return Verdict.OK
        self.below += 1
        fit_good = not (math.isfinite(error) and error > self.good_error)
        if not fit_good:
            self._run = 0
            if self.can_reinitialise and self._since_reinit >= self._wait:
                self._since_reinit = 0
                self._reinit_error = float(error)
                self.reinitialisations += 1
                return Verdict.REINITIALISE
            return Verdict.BELOW
        self.mismatch_frames += 1
        self._run += 1
        if (self.texture_refresh and self._run >= self.refresh_after
                and self._since_refresh >= self.refresh_cooldown):
            self._run = 0
            self._since_refresh = 0
            self.refreshes += 1
            return Verdict.REFRESH
        return Verdict.BELOW

    def as_dict(self) -> dict:
        return {"threshold": self.threshold.as_dict() if self.threshold is not None else None,
                "good_error": self.good_error if math.isfinite(self.good_error) else None,
                "texture_refresh": self.texture_refresh, "refresh_after": self.refresh_after,
                "frames": self.frames, "below": self.below, "reinitialisations": self.reinitialisations,
                "futile_reinitialisations": self.futile_reinitialisations,
                "refreshes": self.refreshes, "mismatch_frames": self.mismatch_frames}
