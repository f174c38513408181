"""The appearance model sent in the stream: learnt from the session's own normalised textures, its size and
number of modes chosen by measured rate-distortion, compressed into the appearance message and decoded again -
exactly what the decoder will draw with - and each frame's coefficients fitted against the decoded model.

The statistical texture model of the paper (Eq. 1, x = x-bar + X xi, a PCA of normalised textures j(i, p),
Eq. 7), learnt here for the person in front of the camera from the first seconds of the session (at the
parameters sent, so the decoder's geometry) instead of from a database, and its parameters xi (Eq. 8) sent
per frame. What it adds over the one-time texture: what geometry alone cannot show (shading as the head turns,
the mouth's interior, eyelids, wrinkles).

The choice (`AppearanceLearner.learn`): the first two thirds of the learning frames train a PCA at each
candidate size, frames of the last third measure it - the mean squared error, over the face a viewer sees, of
the frame the decoder would draw with each number of modes, against the one-time texture's (the gain in dB),
drawn by the analysis-by-synthesis itself - and the rate of each is what its picture compresses to,
amortised over AMORTISE_S, plus the coefficients' bits per frame (their empirical entropy after the noise gate).
The largest gain within the budget wins, if it passes MIN_GAIN_DB (a margin: the frames measured lie in the
learning window, so the gain measured is optimistic); the model sent is then learnt from all the
learning frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.appearance import AppearanceModel
from common.texture_space import CURRENT_CONVENTION
from common.warp import extract_texture, fill_around, normaliser
from protocol.messages import AppearanceMessage, Packet, encode_packet
from protocol.quantiser import APPEARANCE_LIMIT, APPEARANCE_STEPS_PER_SIGMA
from protocol.texture import compress_picture, decode_texture, encode_appearance

SIZES = (48, 64, 96)          # candidate model sizes (square textures)
LEARN_SIZE = max(SIZES)       # the learning textures' size (smaller ones are resized from it)
MODE_COUNTS = (0, 2, 4, 8)    # candidate numbers of modes (up to the session's)
MEASURED_FRAMES = 12          # held-out frames each candidate is drawn on
LEARN_S = 4.0                 # seconds of frames learnt from
MAX_MODES = 8                 # coefficients a frame carries at most (info appearance_modes)
BUDGET_BPS = 800.0            # the model (amortised) and its coefficients together
AMORTISE_S = 60.0             # a model is worth this long (as the bench amortises the setup)
MIN_GAIN_DB = 1.0             # less than this over the one-time texture is not worth sending: the frames measured
#                               lie in the learning window, so the gain measured is optimistic (franck.mp4: +5 dB
#                               measured, +0.6 dB over 30 s; a steady synthetic face: +0.36 measured, -0.16 later)
PICTURE_QUALITY = 80          # WebP quality of the model's picture (the candidates are sized at it too)
HYSTERESIS = 2.0              # the coefficients' noise gate, in steps (as the parameters')


@dataclass(frozen=True)
class AppearanceChoice:
    """What the rate-distortion choice measured for the model picked (size 0: none picked)."""

    size: int
    n_modes: int
    gain_db: float                # over the one-time texture, on the held-out learning frames
    rate_bps: float               # estimated: the picture amortised over AMORTISE_S plus the coefficients
    candidates: tuple             # (size, modes, gain dB, rate bit/s) of every candidate measured


@dataclass(frozen=True)
class CapturedAppearance:
    """An appearance model ready to send: the message, its packet, the decoded model (the decoder's copy) and
    the choice that made it (None: a withdrawal)."""

    message: AppearanceMessage
    packet: Packet
    model: AppearanceModel | None
    choice: AppearanceChoice | None


def withdrawal(epoch: int, number: int, first_seq: int) -> CapturedAppearance:
    """The message that withdraws the model in force (the one-time texture is drawn again from `first_seq`)."""
    message = AppearanceMessage(int(epoch), int(number), int(first_seq), 0, 0, 0, ())
    return CapturedAppearance(message, encode_packet(message), None, None)


def fit_coefficients(model: AppearanceModel, frame: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """The coefficients (mode units: steps of the quantiser) of the face of `frame` at projected `vertices`
    (Eq. 8 against the decoded modes), clipped to the quantiser's limit."""
    texture = extract_texture(frame, vertices, model.size, model.convention)[0]
    return np.clip(model.coefficients(texture), -APPEARANCE_LIMIT, APPEARANCE_LIMIT)


def _pca(X: np.ndarray, k: int):
    """Mean and the first `k` principal directions (unit rows) of the rows of X (n << dimension: through the
    n x n Gram matrix), with each one's standard deviation."""
    mean = X.mean(axis=0)
    D = X - mean
    w, v = np.linalg.eigh(D @ D.T)
    order = np.argsort(w)[::-1][:min(k, len(X) - 1)]
    w, v = np.maximum(w[order], 0.0), v[:, order]
    keep = w > 1e-9 * max(1.0, float(w[0]) if len(w) else 1.0)
    w, v = w[keep], v[:, keep]
    directions = (v.T @ D) / np.sqrt(w)[:, None]
    return mean, directions, np.sqrt(w / max(1, len(X)))


def _entropy_bits(q: np.ndarray) -> float:
    """Empirical entropy (bits per value) of the frame-to-frame changes of integer series q (frames, K)."""
    if len(q) < 2:
        return 0.0
    d = np.diff(q, axis=0)
    bits = 0.0
    for col in d.T:
        _, counts = np.unique(col, return_counts=True)
        p = counts / counts.sum()
        bits += float(-(p * np.log2(p)).sum())
    return bits / max(1, d.shape[1])


def _gated(c: np.ndarray) -> np.ndarray:
    """Coefficient series (frames, K) through the quantiser's noise gate (Quantiser.quantise_hysteresis)."""
    out = np.empty(c.shape, np.int64)
    prev = None
    for i, x in enumerate(c):
        q = np.sign(x) * np.floor(np.abs(x) + 0.5)
        if prev is not None:
            q = np.where(np.abs(x - prev) <= HYSTERESIS, prev, q)
        out[i] = prev = q
    return out


class AppearanceLearner:
    """Collects the session's normalised textures at the parameters sent (`add`) for LEARN_S seconds, and the
    frames of the last third for measuring, then (`learn`) chooses, builds and compresses the model.

    `measure(texture, frame, params)` -> the mean squared error, over the face a viewer sees, of the frame the
    decoder would draw with `texture` (the encoder's analysis-by-synthesis, AnalysisBySynthesis.mse_with)."""

    def __init__(self, fps: float, max_modes: int = MAX_MODES, budget_bps: float = BUDGET_BPS,
                 convention=CURRENT_CONVENTION):
        self.fps = float(fps)
        self.max_modes = int(max_modes)
        self.budget_bps = float(budget_bps)
        self.convention = convention
        self.frames_needed = max(9, int(round(LEARN_S * self.fps)))
        self.n_train = (2 * self.frames_needed) // 3
        self.measure_every = max(1, (self.frames_needed - self.n_train) // MEASURED_FRAMES)
        self._textures: list[np.ndarray] = []
        self._measured: list[tuple] = []          # (frame, parameters sent, texture) of the frames measured on

    @property
    def ready(self) -> bool:
        return len(self._textures) >= self.frames_needed

    def add(self, frame: np.ndarray, vertices: np.ndarray, params) -> None:
        """One frame's face at the projected `vertices` of the parameters `params` sent."""
        if self.ready:
            return
        texture = extract_texture(frame, vertices, (LEARN_SIZE, LEARN_SIZE), self.convention)[0]
        k = len(self._textures)
        self._textures.append(texture)
        if k >= self.n_train and (k - self.n_train) % self.measure_every == 0:
            self._measured.append((frame, np.array(params, float), texture))

    # ---- the choice --------------------------------------------------------------------------------
    def _model(self, size: int, textures: list, n_modes: int) -> AppearanceModel:
        """The PCA model of `textures` at `size` with `n_modes` modes, scaled to APPEARANCE_STEPS_PER_SIGMA
        steps per standard deviation and filled around the face (common.warp.fill_around)."""
        mask = normaliser((size, size), convention=self.convention).mask
        X = np.stack([_resized(t, size)[mask].reshape(-1) for t in textures]).astype(np.float64)
        mean, modes, sigma = _pca(X, n_modes)
        modes = modes * (sigma / APPEARANCE_STEPS_PER_SIGMA)[:, None]
        fill = lambda v: fill_around(v.reshape(-1, 3).astype(np.float32), mask)   # noqa: E731
        return AppearanceModel(fill(mean), np.stack([fill(m) for m in modes]) if len(modes)
                               else np.zeros((0, size, size, 3), np.float32), self.convention)

    def choose(self, base_texture: np.ndarray, measure) -> AppearanceChoice:
        """The rate-distortion choice against the one-time texture (decoded), measured by `measure`."""
        train = self._textures[:self.n_train]
        base_mse = np.mean([measure(base_texture, f, p) for f, p, _ in self._measured])
        counts = sorted({k for k in MODE_COUNTS if k <= self.max_modes} | {self.max_modes})
        candidates = []
        for size in SIZES:
            model = self._model(size, train, self.max_modes)
            picture = model.picture()          # the mean and each mode: what each tile compresses to, alone
            tile_bytes = np.cumsum([len(compress_picture(np.ascontiguousarray(picture[:, j * size:(j + 1) * size]),
                                                         "webp", PICTURE_QUALITY)[1]) for j in range(model.n_modes + 1)])
            coeffs = np.stack([model.coefficients(_resized(t, size)) for _, _, t in self._measured])
            for k in counts:
                sub = AppearanceModel(model.mean, model.modes[:k], self.convention)
                mse = np.mean([measure(sub.texture(c[:k]), f, p) for (f, p, _), c in zip(self._measured, coeffs)])
                gain = 10.0 * np.log10(base_mse / max(mse, 1e-6))
                bits = _entropy_bits(_gated(coeffs[:, :k])) * k if k else 0.0
                rate = 8.0 * tile_bytes[min(k, model.n_modes)] / AMORTISE_S + bits * self.fps
                candidates.append((size, k, round(float(gain), 3), round(float(rate), 1)))
        fits = [c for c in candidates if c[3] <= self.budget_bps and c[2] >= MIN_GAIN_DB]
        if not fits:
            return AppearanceChoice(0, 0, 0.0, 0.0, tuple(candidates))
        size, k, gain, rate = max(fits, key=lambda c: (c[2], -c[3]))
        return AppearanceChoice(size, k, gain, rate, tuple(candidates))

    def learn(self, base_texture: np.ndarray, measure, epoch: int, number: int,
              first_seq: int) -> tuple[CapturedAppearance | None, AppearanceChoice]:
        """(the chosen model, learnt from every frame collected, as the appearance message `number` of `epoch`
        in force from frame `first_seq` - None when no candidate is worth its bits -, the choice)."""
        choice = self.choose(base_texture, measure)
        if not choice.size:
            return None, choice
        model = self._model(choice.size, self._textures, choice.n_modes)
        message = encode_appearance(model.picture(), epoch, number, first_seq, model.gains(), quality=PICTURE_QUALITY,
                                    convention=self.convention)
        decoded = AppearanceModel.from_picture(decode_texture(message), message.gains, self.convention)
        return CapturedAppearance(message, encode_packet(message), decoded, choice), choice


def _resized(texture: np.ndarray, size: int) -> np.ndarray:
    """A learning texture at `size` (area-averaged: as if cut from the frame at that size)."""
    if texture.shape[0] == size:
        return texture
    return cv2.resize(texture, (size, size), interpolation=cv2.INTER_AREA)
