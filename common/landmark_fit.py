"""Least-squares fit of the Candide-3 model (pose, shape units sigma, AUs) to dlib's 68 facial landmarks.

Sec. VIII needs fitted models and the tracker's initialisation (Sec. V) needs a first p; the paper fitted
by hand, we fit Eq. (3) automatically: Levenberg-Marquardt with an analytic Jacobian and Tikhonov priors.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.candide import EYEBALL_VERTICES, Candide, default_model
from common.params import PAPER_AUS, FaceParams
from common.projection import FaceShape, to_model_plane, weak_perspective_jacobian
from common.texture_space import texture_space

# ---------------------------------------------------------------------------------------------------
# The correspondence. dlib's 68 points (iBUG 300-W order) are given in IMAGE terms: "left" is image left,
# which is the subject's right, i.e. model x < 0 (ARCHITECTURE.md: model x points to the face's left =
# image right). Each row: dlib index, the Candide vertices with weights whose mix is the counterpart
# (a plain vertex, or a point interpolated along a Candide edge where dlib has more points than Candide),
# the weight of the row in the fit, and what the feature is.
#
# Jaw contour (dlib 0-16): these are silhouette points; where they land on the face depends on the pose,
# while Candide vertices are fixed points of the surface. Only the chin (8) has a stable counterpart
# (vertex 10, chin tip) and gets weight 0.5; the two chin-side points 7/9 (vertices 65/32) get 0.25; the
# rest of the contour is given a nearby Candide vertex for drawing and evaluation but weight 0 in the fit.
# ---------------------------------------------------------------------------------------------------
DLIB68_TO_CANDIDE: tuple[tuple[int, tuple[tuple[int, float], ...], float, str], ...] = (
    # jaw contour, image left (subject's right, model x < 0) to image right
    (0, ((62, 1.0),), 0.0, "jaw contour at eye level, image left: cheek side 62"),
    (1, ((62, 0.5), (61, 0.5)), 0.0, "jaw contour, image left: between cheek sides 62 and 61"),
    (2, ((61, 1.0),), 0.0, "jaw contour at nose level, image left: cheek side 61"),
    (3, ((61, 0.5), (63, 0.5)), 0.0, "jaw contour, image left: between 61 and jaw 63"),
    (4, ((63, 1.0),), 0.0, "jaw contour at mouth level, image left: jaw 63"),
    (5, ((63, 0.67), (65, 0.33)), 0.0, "jaw contour, image left: jaw 63 towards chin side 65"),
    (6, ((63, 0.33), (65, 0.67)), 0.0, "jaw contour, image left: towards chin side 65"),
    (7, ((65, 1.0),), 0.25, "chin side, image left: vertex 65"),
    (8, ((10, 1.0),), 0.5, "chin tip (menton): vertex 10"),
    (9, ((32, 1.0),), 0.25, "chin side, image right: vertex 32"),
    (10, ((30, 0.33), (32, 0.67)), 0.0, "jaw contour, image right: towards chin side 32"),
    (11, ((30, 0.67), (32, 0.33)), 0.0, "jaw contour, image right: jaw 30 towards chin side 32"),
    (12, ((30, 1.0),), 0.0, "jaw contour at mouth level, image right: jaw 30"),
    (13, ((28, 0.5), (30, 0.5)), 0.0, "jaw contour, image right: between 28 and jaw 30"),
    (14, ((28, 1.0),), 0.0, "jaw contour at nose level, image right: cheek side 28"),
    (15, ((29, 0.5), (28, 0.5)), 0.0, "jaw contour, image right: between cheek sides 29 and 28"),
    (16, ((29, 1.0),), 0.0, "jaw contour at eye level, image right: cheek side 29"),
    # brows (Candide brow: outer 15/48, top 16/49, bottom 18/51, inner 17/50; dlib traces its middle line)
    (17, ((48, 1.0),), 0.5, "image-left brow, outer end: 48 (dlib's ends lie further out and lower)"),
    (18, ((48, 0.5), (49, 0.25), (51, 0.25)), 1.0, "image-left brow, outer half: between 48 and the brow middle"),
    (19, ((49, 0.5), (51, 0.5)), 1.0, "image-left brow, middle: between top 49 and bottom 51"),
    (20, ((50, 0.5), (49, 0.25), (51, 0.25)), 1.0, "image-left brow, inner half: between the middle and 50"),
    (21, ((50, 1.0),), 1.0, "image-left brow, inner end: 50"),
    (22, ((17, 1.0),), 1.0, "image-right brow, inner end: 17"),
    (23, ((17, 0.5), (16, 0.25), (18, 0.25)), 1.0, "image-right brow, inner half: between 17 and the middle"),
    (24, ((16, 0.5), (18, 0.5)), 1.0, "image-right brow, middle: between top 16 and bottom 18"),
    (25, ((15, 0.5), (16, 0.25), (18, 0.25)), 1.0, "image-right brow, outer half: between the middle and 15"),
    (26, ((15, 1.0),), 0.5, "image-right brow, outer end: 15 (as 17)"),
    # nose ridge, top to tip, four evenly spaced points. dlib's nose root sits at the level of the eye
    # corners (y 0.148), not at Candide's 77/78 (0.213), so the ridge is placed at y 0.14, 0.02, -0.10, -0.222
    (27, ((77, 0.25), (78, 0.25), (94, 0.5)), 1.0, "nose root between the eyes: between 77/78 and 94"),
    (28, ((94, 0.83), (5, 0.17)), 1.0, "nose ridge, upper: on 94-5, near 94"),
    (29, ((94, 0.42), (5, 0.58)), 1.0, "nose ridge, lower: on 94-5, near the tip"),
    (30, ((5, 1.0),), 1.0, "nose tip (pronasale): 5"),
    # nose base, image left to right
    (31, ((112, 1.0),), 1.0, "image-left nostril wing base (MPEG-4 ffp 9.5): 112"),
    (32, ((112, 0.5), (6, 0.5)), 1.0, "image-left nostril: between 112 and the base 6"),
    (33, ((6, 1.0),), 1.0, "nose base middle (subnasale, ffp 9.15): 6"),
    (34, ((111, 0.5), (6, 0.5)), 1.0, "image-right nostril: between 111 and the base 6"),
    (35, ((111, 1.0),), 1.0, "image-right nostril wing base (ffp 9.4): 111"),
    # image-left eye (subject's right): Candide lids at x = -0.387 (98/100) and -0.217 (106/108)
    (36, ((53, 1.0),), 1.0, "image-left eye, outer corner: 53"),
    (37, ((98, 1.0),), 1.0, "image-left eye, upper lid, outer third: 98"),
    (38, ((106, 1.0),), 1.0, "image-left eye, upper lid, inner third: 106"),
    (39, ((56, 1.0),), 1.0, "image-left eye, inner corner: 56"),
    (40, ((108, 1.0),), 1.0, "image-left eye, lower lid, inner third: 108"),
    (41, ((100, 1.0),), 1.0, "image-left eye, lower lid, outer third: 100"),
    # image-right eye (subject's left)
    (42, ((23, 1.0),), 1.0, "image-right eye, inner corner: 23"),
    (43, ((105, 1.0),), 1.0, "image-right eye, upper lid, inner third: 105"),
    (44, ((97, 1.0),), 1.0, "image-right eye, upper lid, outer third: 97"),
    (45, ((20, 1.0),), 1.0, "image-right eye, outer corner: 20"),
    (46, ((99, 1.0),), 1.0, "image-right eye, lower lid, outer third: 99"),
    (47, ((107, 1.0),), 1.0, "image-right eye, lower lid, inner third: 107"),
    # outer lip contour, from the image-left corner over the upper lip and back under the lower lip
    (48, ((64, 1.0),), 1.0, "outer lip corner, image left: 64"),
    (49, ((80, 1.0),), 1.0, "upper lip outer edge, image left: 80"),
    (50, ((66, 1.0),), 1.0, "upper lip, image-left peak of the Cupid's bow: 66"),
    (51, ((7, 1.0),), 1.0, "upper lip outer edge, middle: 7"),
    (52, ((33, 1.0),), 1.0, "upper lip, image-right peak of the Cupid's bow: 33"),
    (53, ((79, 1.0),), 1.0, "upper lip outer edge, image right: 79"),
    (54, ((31, 1.0),), 1.0, "outer lip corner, image right: 31"),
    (55, ((85, 1.0),), 1.0, "lower lip outer edge, image right: 85"),
    (56, ((8, 0.65), (85, 0.35)), 1.0, "lower lip outer edge, image right of the middle: on 8-85"),
    (57, ((8, 1.0),), 1.0, "lower lip outer edge, middle: 8"),
    (58, ((8, 0.65), (86, 0.35)), 1.0, "lower lip outer edge, image left of the middle: on 8-86"),
    (59, ((86, 1.0),), 1.0, "lower lip outer edge, image left: 86"),
    # inner lip contour (upper inner lip 82/87/81, lower inner lip 83/40/84: distinct vertices that coincide
    # while the mouth is closed)
    (60, ((89, 1.0),), 1.0, "inner lip corner, image left: 89"),
    (61, ((82, 1.0),), 1.0, "upper inner lip, image left: 82"),
    (62, ((87, 1.0),), 1.0, "upper inner lip, middle: 87"),
    (63, ((81, 1.0),), 1.0, "upper inner lip, image right: 81"),
    (64, ((88, 1.0),), 1.0, "inner lip corner, image right: 88"),
    (65, ((83, 1.0),), 1.0, "lower inner lip, image right: 83"),
    (66, ((40, 1.0),), 1.0, "lower inner lip, middle: 40"),
    (67, ((84, 1.0),), 1.0, "lower inner lip, image left: 84"),
)

# Points averaged by `normalised_mean_error`: the 51 inner points (brows, nose, eyes, lips; iBUG 17-67).
# The jaw contour is left out because it is a silhouette, not a fixed point of the Candide surface.
INNER_51 = tuple(range(17, 68))

# Shape units the 68 landmarks constrain. Left out: cheeks_z and nose_z_extension (depth only, invisible
# in a frontal view) - they stay at the model's standard values.
FIT_SHAPE_UNITS: tuple[str, ...] = (
    "head_height", "eyebrows_vertical_position", "eyes_vertical_position", "eyes_width", "eyes_height",
    "eye_separation_distance", "nose_vertical_position", "nose_pointing_up", "mouth_vertical_position",
    "mouth_width", "eyes_vertical_difference")

# Ranges inside which the mesh does not fold (`folded_triangles` finds no flipped triangle in the frontal
# projection; checked at every corner of the AU box by tests/common/test_landmark_fit.py). A negative jaw
# drop or upper lip raiser would push the lower inner lip through the upper one, so both stop at 0; the
# brow units flip the thin triangles between brow and upper lid beyond these limits.
AU_BOUNDS: dict[str, tuple[float, float]] = {
    "jaw_drop": (0.0, 1.0),
    "upper_lip_raiser": (0.0, 1.0),
    "lip_stretcher": (-0.6, 0.8),
    "lip_corner_depressor": (-0.6, 0.8),
    "brow_lowerer": (-0.1, 0.45),
    "outer_brow_raiser": (-0.2, 0.8),
    "eyes_closed": (-0.3, 1.0),          # 1: the upper lids meet the lower ones (EYELID_PAIRS)
}
DEFAULT_AU_BOUND = (-0.5, 0.5)
# About 70 % of each shape unit's own fold-free range (measured one unit at a time), leaving room for
# the AUs and for combinations.
SU_BOUNDS: dict[str, tuple[float, float]] = {
    "head_height": (-1.0, 2.0),
    "eyebrows_vertical_position": (-0.6, 1.5),
    "eyes_vertical_position": (-1.0, 0.6),
    "eyes_width": (-1.2, 0.6),
    "eyes_height": (-0.2, 0.6),
    "eye_separation_distance": (-0.6, 1.0),
    "nose_vertical_position": (-0.7, 1.5),
    "nose_pointing_up": (-0.6, 1.5),
    "mouth_vertical_position": (-1.5, 0.7),
    "mouth_width": (-1.2, 1.5),
    "eyes_vertical_difference": (-0.5, 0.5),
    "chin_width": (-1.2, 2.0),
}
DEFAULT_SU_BOUND = (-1.5, 1.5)

# Vertices 67-74 are the eyeballs' (pupil) vertices (common.candide.EYEBALL_VERTICES): the triangles that
# use them are slivers inside the eye opening that no AU or SU moves consistently, so they flip at the
# slightest eye shape change - that is the published model, not a fold, and `folded_triangles` ignores them
# (they lie in the interior layer, behind the lids: common.texture_space).


def folded_triangles(points, model: Candide | None = None) -> np.ndarray:
    """Indices (rows of `model.triangles`) of the triangles whose frontal (x, y) orientation in `points` (113,
    2|3 model units) is flipped against the texture space's reference shape (s-bar with the mouth open, where
    the mouth triangles have area too): the mesh folds there. Eyeball slivers are not counted; a triangle
    with (almost) no area, such as the mouth's while the mouth is closed, is not folded."""
    model = model or default_model()
    tri = model.triangles
    keep = ~np.isin(tri, EYEBALL_VERTICES).any(1)

    def signed(p):
        a, b, c = p[tri[:, 0], :2], p[tri[:, 1], :2], p[tri[:, 2], :2]
        return 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])

    ref, now = signed(texture_space(model).reference), signed(np.asarray(points, float))
    return np.flatnonzero(keep & (np.sign(now) != np.sign(ref)) & (np.abs(now) > 1e-7))


# Tikhonov priors, in face units (model-plane units divided by the face's scale 1 + s): one unit of
# sigma (0.1 model units of displacement for most SUs) costs as much as a residual of LAMBDA_SIGMA.
LAMBDA_SIGMA = 0.03
LAMBDA_ALPHA = 0.01
# A single view hardly separates pitch/yaw from the person's shape (a 0.2 rad pitch changes the mean
# residual on real faces by ~1 %), so rx and ry are drawn mildly towards the start (0, or `init`).
LAMBDA_ROTATION = 0.02


# The inner-lip pairs (upper, lower) that coincide while the mouth is closed. Lips pushed through each other
# turn the mouth triangles over (common.candide.MOUTH_TRIANGLES: each holds one pair, so `folded_triangles`
# sees it); `fold_free` also compares the pairs directly, which needs no area threshold.
INNER_LIP_PAIRS = ((87, 40), (81, 83), (82, 84))
# The eyes' (upper lid, lower lid) vertex pairs, which meet when the eyes close (eyes_closed = 1); the eyeball
# triangles behind them are slivers `folded_triangles` does not count, so lids crossing are checked apart.
EYELID_PAIRS = ((98, 100), (106, 108), (97, 99), (105, 107))


def fold_free(points, model: Candide | None = None) -> bool:
    """True when the shape `points` (113, 2|3, model units, frontal) neither folds a triangle nor pushes
    a lower inner lip above the upper one or a lower lid above the upper one."""
    p = np.asarray(points, float)
    holes_ok = all(p[lower, 1] <= p[upper, 1] + 1e-9 for upper, lower in INNER_LIP_PAIRS + EYELID_PAIRS)
    return holes_ok and len(folded_triangles(p, model)) == 0

def _correspondence_matrix():
    c = np.zeros((68, 113))
    w = np.zeros(68)
    for row, mix, weight, _ in DLIB68_TO_CANDIDE:
        for v, a in mix:
            c[row, v] += a
        w[row] = weight
    return c, w


CORRESPONDENCE, POINT_WEIGHTS = _correspondence_matrix()   # (68, 113) mixing matrix, (68,) fit weights


def candide_points(vertices) -> np.ndarray:
    """The Candide counterparts (68, 2) (or (68, 3)) of dlib's 68 points, from projected (113, 2)
    or model (113, 3) vertices."""
    return CORRESPONDENCE @ np.asarray(vertices, float)


def normalised_mean_error(a68, b68, points=INNER_51) -> float:
    """Mean point-to-point distance between a68 and the reference b68 over `points` (default: the 51
    inner points 17-67), divided by the reference's inter-ocular distance |b[36] - b[45]| (outer eye
    corners)."""
    a, b = np.asarray(a68, float), np.asarray(b68, float)
    idx = list(points)
    iod = np.linalg.norm(b[36] - b[45])
    return float(np.linalg.norm(a[idx] - b[idx], axis=1).mean() / iod)


@dataclass
class LandmarkFit:
    """The result of a fit: p (FaceParams over the fitted AUs), the shape units sigma, the mean landmark
    residual in pixels over the fitted points (weight > 0) and the per-point residuals (68,) in pixels."""

    params: FaceParams
    su_names: tuple
    sigma: np.ndarray
    residual_px: float
    residuals: np.ndarray
    iterations: int = 0

    def face_shape(self, model: Candide | None = None) -> FaceShape:
        """The person's FaceShape (Eq. 5) with the fitted sigma and the fitted AU list."""
        return FaceShape(model, self.params.au_names, self.su_names, self.sigma)

    def vertices(self, width: int, height: int, model: Candide | None = None) -> np.ndarray:
        """The 113 projected vertices (113, 2) of the fit, Eq. (3)."""
        return self.face_shape(model).project(self.params.vector(), width, height)


class _LandmarkModel:
    """Eq. (3) restricted to the fitted landmarks, with its Jacobian: x = (1+s) [R (b + S sigma + A alpha)]_xy + t."""

    def __init__(self, model: Candide, au_names, su_names, weights):
        self.keep = np.flatnonzero(weights > 0)
        c = CORRESPONDENCE[self.keep]
        self.w = np.repeat(weights[self.keep], 2)                    # per residual row (x, y interleaved)
        self.base = c @ model.vertices                              # (L, 3)
        self.su = np.einsum("lv,kvd->kld", c, model.su_modes(su_names))  # (S, L, 3)
        self.au = np.einsum("lv,kvd->kld", c, model.au_modes(au_names))  # (A, L, 3)
        self.n_su, self.n_au = len(self.su), len(self.au)

    def points(self, sigma, alpha):
        x = self.base.copy()
        if self.n_su:
            x += np.tensordot(sigma, self.su, axes=1)
        if self.n_au:
            x += np.tensordot(alpha, self.au, axes=1)
        return x

    def evaluate(self, pose, alpha, sigma, obs, k):
        """Weighted residuals (2L,) in face units and the Jacobian blocks wrt pose (2L, 6), alpha, sigma."""
        xy, jac, m = weak_perspective_jacobian(self.points(sigma, alpha), pose)
        w = self.w[:, None] / k
        res = (xy - obs).reshape(-1) * self.w / k
        ja = (self.au @ m.T).reshape(self.n_au, -1).T
        js = (self.su @ m.T).reshape(self.n_su, -1).T
        return res, jac.reshape(-1, 6) * w, ja * w, js * w


def _similarity(src, dst, w):
    """Weighted 2D similarity dst ~ c Rot(theta) src + t (Umeyama): returns c, theta, t."""
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    a, b = src - ms, dst - md
    sxx = (w[:, None] * a * a).sum()
    cross = (w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])).sum()
    dot = (w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])).sum()
    theta = np.arctan2(dot, cross)
    c = np.hypot(cross, dot) / sxx
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    return c, theta, md - c * rot @ ms


def parameter_bounds(au_names, su_names=()) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds (lo, hi) of [pose, alpha, sigma]: rotations within +-1.2 rad (+-pi in-plane), AUs and SUs
    in their fold-free ranges (the fits here and the AAM search, encoder.aam)."""
    lo = [-1.2, -1.2, -np.pi, -0.95, -np.inf, -np.inf]
    hi = [1.2, 1.2, np.pi, 10.0, np.inf, np.inf]
    for names, table, default in ((au_names, AU_BOUNDS, DEFAULT_AU_BOUND), (su_names, SU_BOUNDS, DEFAULT_SU_BOUND)):
        for n in names:
            a, b = table.get(n, default)
            lo.append(a)
            hi.append(b)
    return np.array(lo), np.array(hi)


def _levenberg_marquardt(residual_fn, theta, lo, hi, max_iter=50, tol=1e-7):
    """Minimise |r(theta)|^2 within box bounds: Levenberg-Marquardt on the free variables (those at a
    bound whose gradient points outwards are held there for the step), steps projected onto the box."""
    theta = np.clip(theta, lo, hi)
    r, j = residual_fn(theta)
    cost = r @ r
    mu = 1e-4
    it = 0
    for it in range(1, max_iter + 1):
        g = j.T @ r
        free = ~(((theta <= lo) & (g > 0)) | ((theta >= hi) & (g < 0)))
        jf = j[:, free]
        jtj = jf.T @ jf
        diag = np.diag(jtj).copy() + 1e-12
        improved = False
        for _ in range(12):
            step = np.zeros_like(theta)
            step[free] = np.linalg.solve(jtj + mu * np.diag(diag), -g[free])
            cand = np.clip(theta + step, lo, hi)
            r2, j2 = residual_fn(cand)
            c2 = r2 @ r2
            if c2 < cost:
                improved = True
                break
            mu *= 4.0
        if not improved:
            break
        gain, moved = cost - c2, np.abs(cand - theta).max()
        theta, r, j, cost = cand, r2, j2, c2
        mu = max(mu / 4.0, 1e-9)
        if gain < tol * cost or moved < 1e-9:
            break
    return theta, it


def _prepare(points68, width, height):
    pts = np.asarray(points68, float)
    if pts.shape != (68, 2) or not np.isfinite(pts).all():
        raise ValueError(f"expected 68 finite (u, v) points, got an array of shape {pts.shape}")
    return to_model_plane(pts, width, height)


def _init_pose(lm: _LandmarkModel, obs, init: FaceParams | None, au_names):
    if init is not None:
        p = init.with_aus(au_names).vector()
        return p[:6], p[6:]
    c, theta, t = _similarity(lm.base[:, :2], obs, lm.w[::2])
    return np.array([0.0, 0.0, theta, c - 1.0, t[0], t[1]]), np.zeros(len(au_names))


def _result(fit_params, su_names, sigma, points68, width, height, model, iterations):
    shape = FaceShape(model, fit_params.au_names, su_names, sigma)
    verts = shape.project(fit_params.vector(), width, height)
    residuals = np.linalg.norm(candide_points(verts) - np.asarray(points68, float), axis=1)
    used = POINT_WEIGHTS > 0
    return LandmarkFit(fit_params, tuple(su_names), np.asarray(sigma, float), float(residuals[used].mean()),
                       residuals, iterations)


def fit_landmarks(points68, width, height, au_names=PAPER_AUS, su_names=FIT_SHAPE_UNITS, sigma=None,
                  init: FaceParams | None = None, model: Candide | None = None) -> LandmarkFit:
    """Fit pose, shape units and AUs to 68 landmarks (pixels) of a width x height image, Eq. (3).

    `sigma` given: the shape is held fixed at it (only pose and AUs are fitted - the tracker's
    re-initialisation path). `init`: a FaceParams start (else a similarity transform of the points gives
    scale, in-plane rotation and translation, and out-of-plane rotations and AUs start at 0).
    """
    model = model or default_model()
    au_names, su_names = tuple(au_names), tuple(su_names)
    obs_all = _prepare(points68, width, height)
    lm = _LandmarkModel(model, au_names, su_names, POINT_WEIGHTS)
    obs = obs_all[lm.keep]
    pose0, alpha0 = _init_pose(lm, obs, init, au_names)
    k = 1.0 + pose0[3] if init is None else max(0.05, 1.0 + pose0[3])
    fit_sigma = sigma is None
    sigma_fixed = None if fit_sigma else np.asarray(sigma, float).reshape(len(su_names))
    na, ns = len(au_names), len(su_names)
    lam_a = np.full(na, LAMBDA_ALPHA)
    lam_s = np.full(ns, LAMBDA_SIGMA)

    def residual_fn(theta):
        pose, alpha = theta[:6], theta[6:6 + na]
        sig = theta[6 + na:] if fit_sigma else sigma_fixed
        res, jp, ja, js = lm.evaluate(pose, alpha, sig, obs, k)
        m = len(res)
        rows = [res, lam_a * alpha, LAMBDA_ROTATION * (pose[:2] - pose0[:2])]
        jac = np.zeros((m + na + 2 + (ns if fit_sigma else 0), len(theta)))
        jac[:m, :6] = jp
        jac[:m, 6:6 + na] = ja
        jac[m:m + na, 6:6 + na] = np.diag(lam_a)
        jac[m + na, 0] = jac[m + na + 1, 1] = LAMBDA_ROTATION
        if fit_sigma:
            rows.append(lam_s * sig)
            jac[:m, 6 + na:] = js
            jac[m + na + 2:, 6 + na:] = np.diag(lam_s)
        return np.concatenate(rows), jac

    theta0 = np.concatenate([pose0, alpha0] + ([np.zeros(ns)] if fit_sigma else []))
    lo, hi = parameter_bounds(au_names, su_names if fit_sigma else ())
    theta, iterations = _levenberg_marquardt(residual_fn, theta0, lo, hi)
    params = FaceParams(theta[:6 + na], au_names)
    sig = theta[6 + na:] if fit_sigma else sigma_fixed
    return _result(params, su_names, sig, points68, width, height, model, iterations)


def fit_sequence(points_list, width, height, au_names=PAPER_AUS, su_names=FIT_SHAPE_UNITS,
                 model: Candide | None = None) -> list[LandmarkFit]:
    """Fit several frames of one person jointly: one shared sigma (Eq. 5: the shape is fixed per person),
    per-frame pose and AUs. Each frame starts from its own single-frame fit."""
    model = model or default_model()
    au_names, su_names = tuple(au_names), tuple(su_names)
    if not len(points_list):
        raise ValueError("fit_sequence needs at least one frame of landmarks")
    singles = [fit_landmarks(p, width, height, au_names, su_names, model=model) for p in points_list]
    if len(singles) == 1:
        return singles
    lm = _LandmarkModel(model, au_names, su_names, POINT_WEIGHTS)
    obs = [_prepare(p, width, height)[lm.keep] for p in points_list]
    ks = [1.0 + f.params.scale for f in singles]
    n, na, ns = len(singles), len(au_names), len(su_names)
    per = 6 + na
    lam_a = np.full(na, LAMBDA_ALPHA)
    lam_s = np.full(ns, LAMBDA_SIGMA * np.sqrt(n))   # the prior per frame, as in the single-frame fit
    rows_per = 2 * len(lm.keep) + na

    def residual_fn(theta):
        sig = theta[n * per:]
        res = np.empty(n * rows_per + ns)
        jac = np.zeros((n * rows_per + ns, len(theta)))
        for f in range(n):
            q = theta[f * per:(f + 1) * per]
            r, jp, ja, js = lm.evaluate(q[:6], q[6:], sig, obs[f], ks[f])
            a, m = f * rows_per, len(r)
            res[a:a + m] = r
            res[a + m:a + rows_per] = lam_a * q[6:]
            jac[a:a + m, f * per:f * per + 6] = jp
            jac[a:a + m, f * per + 6:(f + 1) * per] = ja
            jac[a + m:a + rows_per, f * per + 6:(f + 1) * per] = np.diag(lam_a)
            jac[a:a + m, n * per:] = js
        res[n * rows_per:] = lam_s * sig
        jac[n * rows_per:, n * per:] = np.diag(lam_s)
        return res, jac

    theta0 = np.concatenate([f.params.vector() for f in singles] + [np.mean([f.sigma for f in singles], 0)])
    lo1, hi1 = parameter_bounds(au_names)
    lo_s, hi_s = parameter_bounds((), su_names)
    lo = np.concatenate([np.tile(lo1, n), lo_s[6:]])
    hi = np.concatenate([np.tile(hi1, n), hi_s[6:]])
    theta, iterations = _levenberg_marquardt(residual_fn, theta0, lo, hi)
    sig = theta[n * per:]
    return [_result(FaceParams(theta[f * per:(f + 1) * per], au_names), su_names, sig, points_list[f],
                    width, height, model, iterations) for f in range(n)]


def project_points(params: FaceParams, width: int, height: int, su_names=(), sigma=(),
                   model: Candide | None = None) -> np.ndarray:
    """The Candide counterparts (68, 2) in pixels of dlib's points for a parameter set (Eq. 3)."""
    shape = FaceShape(model, params.au_names, su_names, sigma)
    return candide_points(shape.project(params.vector(), width, height))
