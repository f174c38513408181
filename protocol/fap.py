"""MPEG-4 Facial Animation Parameters: Candide AU parameters and head pose to FAPs in FAPU units and back,
and the standard ASCII `.fap` file (ISO/IEC 14496-2 FBA; the paper's Sec. IV requirement 2-3).

An AUV's vertex displacement is written in the basis of the model's FAP units by least squares (README).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from common.candide import Candide, default_model

N_FAPS = 68
FAP_NAMES = (
    "viseme", "expression", "open_jaw", "lower_t_midlip", "raise_b_midlip", "stretch_l_cornerlip",
    "stretch_r_cornerlip", "lower_t_lip_lm", "lower_t_lip_rm", "raise_b_lip_lm", "raise_b_lip_rm",
    "raise_l_cornerlip", "raise_r_cornerlip", "thrust_jaw", "shift_jaw", "push_b_lip", "push_t_lip",
    "depress_chin", "close_t_l_eyelid", "close_t_r_eyelid", "close_b_l_eyelid", "close_b_r_eyelid",
    "yaw_l_eyeball", "yaw_r_eyeball", "pitch_l_eyeball", "pitch_r_eyeball", "thrust_l_eyeball",
    "thrust_r_eyeball", "dilate_l_pupil", "dilate_r_pupil", "raise_l_i_eyebrow", "raise_r_i_eyebrow",
    "raise_l_m_eyebrow", "raise_r_m_eyebrow", "raise_l_o_eyebrow", "raise_r_o_eyebrow", "squeeze_l_eyebrow",
    "squeeze_r_eyebrow", "puff_l_cheek", "puff_r_cheek", "lift_l_cheek", "lift_r_cheek", "shift_tongue_tip",
    "raise_tongue_tip", "thrust_tongue_tip", "raise_tongue", "tongue_roll", "head_pitch", "head_yaw",
    "head_roll", "lower_t_midlip_o", "raise_b_midlip_o", "stretch_l_cornerlip_o", "stretch_r_cornerlip_o",
    "lower_t_lip_lm_o", "lower_t_lip_rm_o", "raise_b_lip_lm_o", "raise_b_lip_rm_o", "raise_l_cornerlip_o",
    "raise_r_cornerlip_o", "stretch_l_nose", "stretch_r_nose", "raise_nose", "bend_nose", "raise_l_ear",
    "raise_r_ear", "pull_l_ear", "pull_r_ear")
HEAD_PITCH, HEAD_YAW, HEAD_ROLL = 48, 49, 50
ANGLE_UNIT = 1e-5          # the MPEG-4 angle unit AU, radians
VISEME_VALUES = 4          # FAP 1 in a .fap value line: viseme_select1, viseme_select2, viseme_blend, viseme_def
EXPRESSION_VALUES = 6      # FAP 2: expression_select1, intensity1, select2, intensity2, init_face, expression_def
MAX_FRAMES = 10_000_000


class FapFileError(ValueError):
    """A `.fap` file that cannot be read (missing, malformed), with the reason and line."""


def _round(x) -> np.ndarray:
    x = np.asarray(x, float)
    return (np.sign(x) * np.floor(np.abs(x) + 0.5)).astype(np.int64)


class FapConverter:
    """Linear map between Candide parameters p' = [rx, ry, rz, scale, tx, ty, alpha] and FAP values.

    FAPs 48-50 are the head angles in AU (1e-5 rad): head_pitch = rx, head_yaw = ry, head_roll = rz,
    since R = Rz Ry Rx in model axes (x to the face's left, y up, z out of the face) turns the nose down
    for rx > 0, to the face's left for ry > 0 and the top of the head to the face's right for rz > 0,
    the positive directions of FAPs 48, 49, 50 (down, left, right). Each AU column alpha_j is written as
    FAP values f_j = argmin || B f - A_j || over the model's FAP units with a FAPU tag, B's column k being
    FAPU(k) times FAP unit k's displacement (a FAP value of 1 moves its vertices by one FAPU); the inverse
    is the least-squares alpha in that same vertex space, alpha = (B M)^+ B f, exact on f = M alpha.
    scale, tx, ty are not FAPs (MPEG-4 places the head in the scene graph): they map to nothing."""

    def __init__(self, au_names, model: Candide | None = None):
        self.model = model or default_model()
        self.au_names = tuple(au_names)
        fapu = self.model.fapu
        units = [u for u in self.model.animation_units if u.fap_number is not None and u.fapu]
        self.fap_numbers = np.array([u.fap_number for u in units])
        basis = np.stack([fapu[u.fapu] * u.displacement.ravel() for u in units], axis=1)   # B, (339, K)
        modes = self.model.au_modes(self.au_names).reshape(len(self.au_names), -1).T           # A, (339, n)
        coef = np.linalg.lstsq(basis, modes, rcond=None)[0] if len(self.au_names) else np.zeros((len(units), 0))
        coef[np.abs(coef) < 1e-9] = 0.0
        # M: FAP value per unit AU, (68, n), rows indexed by FAP number - 1
        self.matrix = np.zeros((N_FAPS, len(self.au_names)))
        self.matrix[self.fap_numbers - 1] = coef
        # relative residual of each AU's displacement outside the FAP basis
        fit = basis @ coef
        norm = np.linalg.norm(modes, axis=0)
        self.residual = np.where(norm > 0, np.linalg.norm(fit - modes, axis=0) / np.where(norm > 0, norm, 1), 0.0)
        full = np.zeros((basis.shape[0], N_FAPS))
        full[:, self.fap_numbers - 1] = basis
        self._basis = full                                    # B over all 68 FAPs (zero columns untagged)
        self._inverse = np.linalg.pinv(full @ self.matrix) @ full if len(self.au_names) else np.zeros((0, N_FAPS))

    @property
    def mask(self) -> np.ndarray:
        """The FAPs this AU set produces, plus the three head angles: (68,) bool, index = FAP number - 1."""
        m = np.any(self.matrix != 0, axis=1)
        m[[HEAD_PITCH - 1, HEAD_YAW - 1, HEAD_ROLL - 1]] = True
        return m

    def to_faps(self, params) -> np.ndarray:
        """(N, 6 + n) parameter rows to (N, 68) integer FAP values (index = FAP number - 1)."""
        p = np.atleast_2d(np.asarray(params, float))
        if p.shape[1] != 6 + len(self.au_names):
            raise ValueError(f"expected {6 + len(self.au_names)} parameters per row, got {p.shape[1]}")
        f = p[:, 6:] @ self.matrix.T
        f[:, HEAD_PITCH - 1] = p[:, 0] / ANGLE_UNIT
        f[:, HEAD_YAW - 1] = p[:, 1] / ANGLE_UNIT
        f[:, HEAD_ROLL - 1] = p[:, 2] / ANGLE_UNIT
        return _round(f)

    def from_faps(self, faps) -> np.ndarray:
        """(N, 68) FAP values to (N, 6 + n) parameter rows; scale, tx and ty are 0."""
        f = np.atleast_2d(np.asarray(faps, float))
        out = np.zeros((len(f), 6 + len(self.au_names)))
        out[:, 0] = f[:, HEAD_PITCH - 1] * ANGLE_UNIT
        out[:, 1] = f[:, HEAD_YAW - 1] * ANGLE_UNIT
        out[:, 2] = f[:, HEAD_ROLL - 1] * ANGLE_UNIT
        if len(self.au_names):
            g = f.copy()
            g[:, [HEAD_PITCH - 1, HEAD_YAW - 1, HEAD_ROLL - 1]] = 0
            out[:, 6:] = g @ self._inverse.T
        return out


# ---- the .fap file ------------------------------------------------------------------------------
@dataclass
class FapSequence:
    """A `.fap` file in memory: per frame a mask (68 bools) and values (68 ints, 0 where unmasked);
    FAP 1 and 2 carry 4 and 6 integers (visemes, expressions) kept as they are."""

    name: str
    fps: float
    masks: np.ndarray                  # (N, 68) bool
    values: np.ndarray                 # (N, 68) int64
    frame_numbers: np.ndarray = None   # (N,) int64, 0.. by default
    visemes: np.ndarray = None         # (N, 4) int64
    expressions: np.ndarray = None     # (N, 6) int64
    version: str = "2.1"

    def __post_init__(self):
        n = len(self.masks)
        self.masks = np.asarray(self.masks, bool).reshape(n, N_FAPS)
        self.values = np.where(self.masks, np.asarray(self.values, np.int64).reshape(n, N_FAPS), 0)
        self.values[:, :2] = 0             # FAPs 1 and 2 live in `visemes` and `expressions`
        self.frame_numbers = (np.arange(n, dtype=np.int64) if self.frame_numbers is None
                              else np.asarray(self.frame_numbers, np.int64).reshape(n))
        self.visemes = (np.zeros((n, VISEME_VALUES), np.int64) if self.visemes is None
                        else np.asarray(self.visemes, np.int64).reshape(n, VISEME_VALUES))
        self.expressions = (np.zeros((n, EXPRESSION_VALUES), np.int64) if self.expressions is None
                            else np.asarray(self.expressions, np.int64).reshape(n, EXPRESSION_VALUES))
        if not self.name or any(c.isspace() for c in self.name):
            raise ValueError(f"a .fap sequence name is one word, got {self.name!r}")

    def __len__(self):
        return len(self.masks)

    def __eq__(self, other):
        return (isinstance(other, FapSequence) and self.name == other.name and self.fps == other.fps
                and self.version == other.version
                and all(np.array_equal(getattr(self, k), getattr(other, k))
                        for k in ("masks", "values", "frame_numbers", "visemes", "expressions")))

    def to_text(self) -> str:
        lines = [f"{self.version} {self.name} {self.fps:g} {len(self)}"]
        for i in range(len(self)):
            m = self.masks[i]
            lines.append(" ".join("1" if b else "0" for b in m))
            vals = [str(int(self.frame_numbers[i]))]
            for k in np.flatnonzero(m):
                if k == 0:
                    vals += [str(int(x)) for x in self.visemes[i]]
                elif k == 1:
                    vals += [str(int(x)) for x in self.expressions[i]]
                else:
                    vals.append(str(int(self.values[i, k])))
            lines.append(" ".join(vals))
        return "\n".join(lines) + "\n"

    def write(self, path) -> None:
        with open(path, "w", encoding="ascii", newline="\n") as fh:
            fh.write(self.to_text())


def parse_fap(text: str, source: str = "<fap>") -> FapSequence:
    """Parse `.fap` text: `#` comment lines and blank lines are skipped; header `version name fps count`,
    then per frame a mask line of 68 0/1 and a value line (frame number, then the masked FAPs' values)."""
    lines = [(i + 1, ln.split()) for i, ln in enumerate(text.splitlines())
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise FapFileError(f"{source}: empty .fap file")
    no, head = lines[0]
    if len(head) != 4:
        raise FapFileError(f"{source}:{no}: header must be 'version name frame_rate frame_count', got {' '.join(head)!r}")
    version, name, fps_s, count_s = head
    if version != "2.1":
        raise FapFileError(f"{source}:{no}: unsupported .fap version {version!r} (2.1)")
    try:
        fps, count = float(fps_s), int(count_s)
    except ValueError:
        raise FapFileError(f"{source}:{no}: bad frame rate or frame count in the header") from None
    if not (np.isfinite(fps) and 0 < fps <= 1000) or not (0 <= count <= MAX_FRAMES):
        raise FapFileError(f"{source}:{no}: frame rate {fps_s} or frame count {count_s} out of range")
    body = lines[1:]
    if len(body) != 2 * count:
        raise FapFileError(f"{source}: header announces {count} frames ({2 * count} lines), file has {len(body)} lines")
    masks = np.zeros((count, N_FAPS), bool)
    values = np.zeros((count, N_FAPS), np.int64)
    frames = np.zeros(count, np.int64)
    visemes = np.zeros((count, VISEME_VALUES), np.int64)
    expressions = np.zeros((count, EXPRESSION_VALUES), np.int64)
    for f in range(count):
        (mno, mtok), (vno, vtok) = body[2 * f], body[2 * f + 1]
        if len(mtok) != N_FAPS or any(t not in ("0", "1") for t in mtok):
            raise FapFileError(f"{source}:{mno}: a mask line has {N_FAPS} values 0 or 1")
        m = np.array([t == "1" for t in mtok])
        need = 1 + int(m[2:].sum()) + (VISEME_VALUES if m[0] else 0) + (EXPRESSION_VALUES if m[1] else 0)
        if len(vtok) != need:
            raise FapFileError(f"{source}:{vno}: value line has {len(vtok)} numbers, its mask needs {need}")
        try:
            nums = [int(t) for t in vtok]
        except ValueError:
            raise FapFileError(f"{source}:{vno}: FAP values must be integers") from None
        frames[f] = nums[0]
        if f and frames[f] <= frames[f - 1]:
            raise FapFileError(f"{source}:{vno}: frame number {frames[f]} after {frames[f - 1]}")
        j = 1
        for k in np.flatnonzero(m):
            if k == 0:
                visemes[f] = nums[j:j + VISEME_VALUES]
                j += VISEME_VALUES
            elif k == 1:
                expressions[f] = nums[j:j + EXPRESSION_VALUES]
                j += EXPRESSION_VALUES
            else:
                values[f, k] = nums[j]
                j += 1
        masks[f] = m
    try:
        return FapSequence(name, fps, masks, values, frames, visemes, expressions, version)
    except ValueError as e:
        raise FapFileError(f"{source}: {e}") from None


def read_fap(path) -> FapSequence:
    try:
        with open(path, "r", encoding="ascii") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise FapFileError(f"no such .fap file: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise FapFileError(f"cannot read .fap file {path}: {e}") from None
    return parse_fap(text, os.fspath(path))


def track_to_fap(params, au_names, fps: float, name: str = "mbvp", model: Candide | None = None) -> FapSequence:
    """Parameter rows (N, 6 + n) as a FapSequence masked to the FAPs the AU set and the head angles use."""
    conv = FapConverter(au_names, model)
    values = conv.to_faps(params)
    masks = np.repeat(conv.mask[None], len(values), axis=0)
    return FapSequence(name, float(fps), masks, values)


def fap_to_params(seq: FapSequence, au_names, model: Candide | None = None) -> np.ndarray:
    """Parameter rows (N, 6 + n) of a FapSequence (unmasked FAPs count as 0; scale, tx, ty are 0)."""
    return FapConverter(au_names, model).from_faps(seq.values)
