"""The appearance model sent in the stream: learnt from the session's own normalised textures, its size and
number of modes chosen by measured rate-distortion, compressed into the appearance message and decoded again -
exactly what the decoder will draw with - and each frame's coefficients fitted against the decoded model.

The statistical texture model of the paper (Eq. 1, x = x-bar + X xi, a PCA of normalised textures j(i, p),
Eq. 7), learnt here for the person in front of the camera from the first seconds of the session (at the
parameters sent, so the decoder's geometry) instead of from a database, and its parameters xi (Eq. 8) sent
per frame. What it adds over the one-time texture: what geometry alone cannot show (shading as the head turns,
the mouth's interior, eyelids, wrinkles).

The choice (`Learning.run`, started by `AppearanceLearner.start` LEARN_AT_S into the call, then every
RELEARN_EVERY_S while the budget has room): a sample of the call's textures so far, all but the last
MEASURE_SPAN_S, trains a PCA at each candidate size (its modes low-passed: MODE_BLUR_TEXELS). Each candidate (size,
number of modes, picture quality) is coded and decoded again, and frames of that last span measure it: the mean
squared error, over the face a viewer sees, of the frame the decoder would draw with the decoded model
(coefficients fitted against the decoded modes, in whole steps), against what it draws now (the one-time texture,
or the model in force; the gain in dB), drawn by the analysis-by-synthesis itself. Its rate is its message plus the
models sent before, amortised over the call (at least AMORTISE_S), plus the coefficients' bits per frame (their
empirical entropy after the noise gate). The search is greedy: every size and number of modes at the codec's middle
quality, then its other qualities for the best of those within the budget. The largest gain within the budget
wins, if it passes MIN_GAIN_DB (a margin); the model sent is then learnt from the whole sample. Learning from a
sample of the whole call is what makes a later model better: on franck.mp4's 20-30 s, a model of 4 modes at 96^2
learnt from the first 4 s gains 0.6 dB over the one-time texture, one learnt from the first 20 s 2.0 dB (no
scene, the outline).
"""
from __future__ import annotations

import dataclasses
import os
import pickle
import subprocess
import sys
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from common.appearance import AppearanceModel
from common.texture_space import CURRENT_CONVENTION
from common.warp import fill_around, normaliser
from protocol.messages import MAX_APPEARANCE_MODES, AppearanceMessage, Packet, encode_packet
from protocol.quantiser import APPEARANCE_LIMIT, APPEARANCE_STEPS_PER_SIGMA, Quantiser, QuantiserEntry
from protocol.texture import decode_texture, encode_appearance, picture_codec

SIZES = (48, 64, 96)          # candidate model sizes (square textures)
LEARN_SIZE = max(SIZES)       # the learning textures' size (smaller ones are resized from it)
MODE_COUNTS = (0, 2, 4, 8)    # candidate numbers of modes (up to the session's)
MEASURED_FRAMES = 12          # held-out frames each candidate is drawn on
LEARN_AT_S = 8.0              # the first learning, this far into the call ...
RELEARN_EVERY_S = 30.0        # ... then again this often, from a sample of the whole call so far
SAMPLE_EVERY = 4              # a texture of every 4th frame is kept ...
MAX_SAMPLES = 240             # ... up to this many (then every other one goes and the sampling halves)
MEASURE_SPAN_S = 2.5          # the candidates are measured on frames of the last seconds, trained on the rest
MAX_MODES = 8                 # coefficients a frame carries at most (info appearance_modes)
BUDGET_BPS = 800.0            # the model (amortised) and its coefficients together
AMORTISE_S = 60.0             # a model is worth this long (as the bench amortises the setup)
MIN_GAIN_DB = 0.5             # less than this over what is drawn now is not worth sending (a margin for a measure on
#                               frames that follow the training closely; measured as decoded, it errs low rather than
#                               high: franck 30 s, the model chosen measures +1.01 dB and gains +2.1 over the call's
#                               remaining 22 s; on the steady synthetic default every candidate measures below 0)
# the model picture's candidate qualities, per codec: the picture is coded at each and the decoded model measured,
# for its fidelity shows in the face (franck 30 s, 96^2, 2 modes: AVIF 50 / 60 / 70 at 2.4 / 3.3 / 4.4 KB give
# 27.87 / 28.08 / 28.11 dB over the outline from 8 s on; WebP 80, the one quality before, 27.86 dB at 3.7 KB). AVIF
# stops at 70: with 4 modes at 48^2, 80 bought 0.10 dB for 1 KB more (0.36 dB per kbit/s over a 30 s call)
PICTURE_QUALITIES = {"avif": (50, 60, 70), "webp": (70, 80, 90), "jpeg": (70, 80, 90)}
MODE_BLUR_TEXELS = 0.7        # the modes' low-pass (Gaussian sigma in texels at LEARN_SIZE, scaled with the size): a
#                               PCA of a few dozen textures puts noise into its modes' fine detail, which each frame's
#                               coefficients would paint onto the face and the picture would pay for (franck 30 s,
#                               96^2, 2 modes, AVIF 60: 3340 -> 2878 B and 28.08 -> 28.13 dB; sigma 1.2: 2524 B, 28.06)
MODE_SCALES = (1, 2, 3)       # candidate mode scales: the modes sent at the model's size or 2 or 3 times smaller
MIN_MODE_TILE = 32            # ... but no smaller than this. Modes are smoother than the mean: franck 30 s, from 8 s
#                               on, AVIF 70: 2 modes at 96^2, 3634 B, 28.16 dB; 4 modes at 48^2 beside a 96^2 mean,
#                               3329 B, 28.35 dB; at 32^2, 2856 B, 28.24 dB
HYSTERESIS = 2.0              # the coefficients' noise gate, in steps (as the parameters')
COEFFICIENTS = Quantiser([QuantiserEntry(1.0, APPEARANCE_LIMIT)] * MAX_APPEARANCE_MODES)   # info's rows for them


@dataclass(frozen=True)
class AppearanceChoice:
    """What the rate-distortion choice measured for the model picked (size 0: none picked)."""

    size: int
    n_modes: int
    mode_scale: int               # the modes are sent this many times smaller than the mean
    quality: int                  # the picture's (its codec's scale)
    gain_db: float                # over what was drawn (texture or model in force), on frames the training left out
    rate_bps: float               # estimated: the models sent, this one's picture included, amortised over the
    #                               call (at least AMORTISE_S), plus the coefficients
    candidates: tuple             # (size, modes, mode scale, quality, gain dB, rate bit/s) of every candidate measured

    def as_dict(self) -> dict:
        """The choice for a report (JSON), its candidates apart."""
        return {"size": self.size, "modes": self.n_modes, "mode_scale": self.mode_scale, "quality": self.quality,
                "gain_db": self.gain_db, "rate_bps": self.rate_bps}

    @property
    def best_candidate(self) -> tuple | None:
        """The candidate of the largest gain measured, budget or not (None: none measured)."""
        return best(self.candidates) if self.candidates else None


def best(candidates):
    """Of candidate tuples (size, modes, scale, quality, gain dB, rate bit/s): the largest gain, the lower rate of
    equal ones."""
    return max(candidates, key=lambda c: (c[4], -c[5]))


@dataclass(frozen=True)
class LearningOutcome:
    """What one learning that came due did: its time in the call, the frame coded when it ended, what came of it
    (`outcome`: SENT, NONE_WORTH_IT, NO_ROOM, TOO_FEW_FRAMES, FAILED), the choice it measured (None when it did
    not run) and the bytes of the model sent (0: none)."""

    SENT: ClassVar[str] = "sent"
    NONE_WORTH_IT: ClassVar[str] = "none worth its bits"      # no candidate gained MIN_GAIN_DB within the budget
    NO_ROOM: ClassVar[str] = "no room in the budget"           # not run: the models sent use the budget
    TOO_FEW_FRAMES: ClassVar[str] = "too few frames"           # not run: the sample is too small
    FAILED: ClassVar[str] = "failed"                           # its process failed (logged)

    at_s: float
    seq: int
    outcome: str
    choice: "AppearanceChoice | None" = None
    message_bytes: int = 0

    def as_dict(self) -> dict:
        """The outcome for a report (JSON): the choice's size, modes, scale, quality, gain and rate, if it ran."""
        d = {"at_s": round(self.at_s, 2), "seq": self.seq, "outcome": self.outcome, "bytes": self.message_bytes}
        if self.choice is not None:
            top = self.choice.best_candidate
            d.update(self.choice.as_dict(), best_candidate=list(top) if top else None)
        return d

    def describe(self) -> str:
        """One line about it (the encoder's progress)."""
        text = f"appearance learning due at {self.at_s:.1f} s: {self.outcome}"
        c = self.choice
        if self.outcome == self.SENT and c is not None:
            smaller = c.size // c.mode_scale
            modes = f" (the modes at {smaller}x{smaller})" if c.mode_scale > 1 and c.n_modes else ""
            text += (f", {c.n_modes} modes at {c.size}x{c.size}{modes} ({self.message_bytes} bytes), "
                     f"+{c.gain_db:.2f} dB measured, ~{c.rate_bps:.0f} bit/s")
        elif c is not None and c.candidates:
            size, k, _, _, gain, rate = c.best_candidate
            text += f" (the best candidate: {k} modes at {size}x{size}, {gain:+.2f} dB for ~{rate:.0f} bit/s)"
        return text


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
    values = normaliser(model.size, colour=True, convention=model.convention).vector(frame, vertices)
    return np.clip(model.coefficients_of_face(values), -APPEARANCE_LIMIT, APPEARANCE_LIMIT)


def pca(X: np.ndarray, k: int):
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
    """Coefficient series (frames, K) through the quantiser's noise gate, as the encoder sends them."""
    rows = Quantiser(COEFFICIENTS.entries[:c.shape[1]])
    out = np.empty(c.shape, np.int64)
    prev = None
    for i, x in enumerate(c):
        out[i] = prev = rows.quantise_hysteresis(x, prev, HYSTERESIS)
    return out


class AppearanceLearner:
    """Keeps a sample of the session's normalised textures at the parameters sent (`add`: every SAMPLE_EVERY-th
    frame, thinned to MAX_SAMPLES as the call goes on, so the sample spans the whole call) and the last frames
    for measuring; when a learning is `due` (LEARN_AT_S into the call, then each RELEARN_EVERY_S), `start` takes
    a snapshot of it (a Learning, which chooses, builds and compresses a model - trained on the samples before
    the last MEASURE_SPAN_S, measured on frames of that span, so the gain measured is one on frames the training
    has not seen). The budget's figures (models sent) survive a `restart`."""

    def __init__(self, fps: float, max_modes: int = MAX_MODES, budget_bps: float = BUDGET_BPS,
                 convention=CURRENT_CONVENTION, codec: str | None = None):
        self.fps = float(fps)
        self.codec = picture_codec() if codec is None else codec.lower().replace("jpg", "jpeg")
        if self.codec not in PICTURE_QUALITIES:
            raise ValueError(f"unknown appearance picture codec {codec!r} ({', '.join(PICTURE_QUALITIES)})")
        self.max_modes = int(max_modes)
        self.budget_bps = float(budget_bps)
        self.convention = convention
        self.models_bytes = 0                               # of the models sent so far (for the budget)
        self.models_sent = 0
        self.refused: str | None = None                     # why the last `start` gave no learning
        self.restart()

    def restart(self) -> None:
        """Forget the sample and start the schedule again (the one-time texture changed: what was learnt against
        the old one is of no use); the models sent still count against the budget."""
        self.frames_seen = 0
        self.stride = SAMPLE_EVERY
        self._samples: list[tuple[int, np.ndarray]] = []     # (frame count when taken, texture)
        span = max(MEASURED_FRAMES, int(round(MEASURE_SPAN_S * self.fps / SAMPLE_EVERY)))
        self._recent: deque = deque(maxlen=span)            # (frame count, frame, parameters sent, texture)
        self._next = max(3 * SAMPLE_EVERY * MEASURED_FRAMES, int(round(LEARN_AT_S * self.fps)))

    @property
    def due(self) -> bool:
        """Whether a learning is due now (the caller then calls `start`, or `skip`)."""
        return self.frames_seen >= self._next

    def skip(self) -> None:
        """No learning now: the next one RELEARN_EVERY_S later."""
        self._next = self.frames_seen + int(round(RELEARN_EVERY_S * self.fps))

    def add(self, frame: np.ndarray, vertices: np.ndarray, params) -> None:
        """One frame's face at the projected `vertices` of the parameters `params` sent."""
        self.frames_seen += 1
        if self.frames_seen % self.stride:
            return
        # the face's pixels only (filled around when learning, in the learning's process: half the cost here)
        warp = normaliser((LEARN_SIZE, LEARN_SIZE), colour=True, convention=self.convention)
        values = np.clip(np.rint(warp.vector(frame, vertices)), 0, 255).astype(np.uint8).reshape(-1, 3)
        self._samples.append((self.frames_seen, values))
        self._recent.append((self.frames_seen, frame, np.array(params, float), values))
        if len(self._samples) > MAX_SAMPLES:               # the call goes on: keep every other, sample half as often
            self._samples = self._samples[1::2]
            self.stride *= 2

    def start(self) -> "Learning | None":
        """The learning that is due, as a snapshot another thread may run (`Learning.run`), or None when the
        budget has no room for another model (about half the average size of those sent) or the sample is too
        small (`refused` says which); the next learning is scheduled RELEARN_EVERY_S later either way."""
        self.skip()
        elapsed_s = self.frames_seen / self.fps
        if self.models_bytes and (8.0 * self.models_bytes * (1.0 + 0.5 / self.models_sent)
                                  / max(AMORTISE_S, elapsed_s)) > self.budget_bps:
            self.refused = LearningOutcome.NO_ROOM
            return None
        first = self._recent[0][0]
        n_train = sum(n < first for n, _ in self._samples)     # the sample is in time order: the training is its start
        if n_train < 2 * MEASURED_FRAMES:
            self.refused = LearningOutcome.TOO_FEW_FRAMES
            return None
        self.refused = None
        recent = list(self._recent)
        step = max(1, len(recent) // MEASURED_FRAMES)
        measured = tuple((f, p, t) for _, f, p, t in recent[::step][:MEASURED_FRAMES])
        return Learning(tuple(t for _, t in self._samples), n_train, measured, elapsed_s, self.models_bytes,
                        self.max_modes, self.budget_bps, self.fps, self.convention, self.codec)

    def sent(self, learned: "LearnedModel") -> None:
        """A model of this learner's went out: it counts against the budget from now on."""
        self.models_bytes += len(learned.message.data)
        self.models_sent += 1


@dataclass(frozen=True)
class LearnedModel:
    """A chosen model: its message (compressed picture and gains; epoch, number and first frame still 0) and the
    model as the decoder will decode it."""

    message: AppearanceMessage
    model: AppearanceModel
    choice: AppearanceChoice

    def captured(self, epoch: int, number: int, first_seq: int) -> CapturedAppearance:
        """The appearance message `number` of `epoch` in force from frame `first_seq`, ready to send."""
        message = dataclasses.replace(self.message, epoch=int(epoch), number=int(number), first_seq=int(first_seq))
        return CapturedAppearance(message, encode_packet(message), self.model, self.choice)


@dataclass(frozen=True)
class Learning:
    """One learning's inputs (a snapshot of the learner's sample): `run` it in any thread."""

    textures: tuple               # the sample (LEARN_SIZE^2, the face's pixels only): the chosen model's training set
    n_train: int                  # ... the first of which train the candidates
    measured: tuple               # (frame, parameters sent, texture) to measure them on
    elapsed_s: float
    models_bytes: int             # of the models sent before
    max_modes: int
    budget_bps: float
    fps: float
    convention: int
    codec: str                    # the model picture's (avif, webp, jpeg)

    def _model(self, size: int, textures, n_modes: int) -> AppearanceModel:
        """The PCA model of `textures` at `size` with `n_modes` modes, low-passed (MODE_BLUR_TEXELS), scaled to
        APPEARANCE_STEPS_PER_SIGMA steps per standard deviation and filled around the face
        (common.warp.fill_around)."""
        mask = normaliser((size, size), convention=self.convention).mask
        X = np.stack([_resized(t, size)[mask].reshape(-1) for t in textures]).astype(np.float64)
        mean, modes, sigma = pca(X, n_modes)
        modes = modes * (sigma / APPEARANCE_STEPS_PER_SIGMA)[:, None]
        fill = lambda v: fill_around(v.reshape(-1, 3).astype(np.float32), mask)   # noqa: E731
        blur = MODE_BLUR_TEXELS * size / LEARN_SIZE
        smooth = lambda m: cv2.GaussianBlur(m, (0, 0), blur) if blur > 0 else m   # noqa: E731
        return AppearanceModel(fill(mean), np.stack([smooth(fill(m)) for m in modes]) if len(modes)
                               else np.zeros((0, size, size, 3), np.float32), self.convention)

    def _coded(self, model: AppearanceModel, quality: int, scale: int) -> tuple[AppearanceMessage, AppearanceModel]:
        """`model` as its message (picture at `quality`, modes `scale` times smaller; epoch, number and first frame
        0) and as the decoder will decode it."""
        gains = np.float32(model.gains(scale))
        message = encode_appearance(model.picture(gains, scale), 0, 0, 0, gains, codec=self.codec, quality=quality,
                                    convention=self.convention, mode_scale=scale)
        decoded = AppearanceModel.from_picture(decode_texture(message), message.gains, self.convention, scale)
        return message, decoded

    def choose(self, current, measure, train, measured) -> AppearanceChoice:
        """The rate-distortion choice against what is drawn now (`current`: the one-time texture, decoded, or the
        model in force), measured by `measure(texture, frame, params)`; `train`: the training textures, `measured`:
        as the field, both filled around the face. Each candidate (size, modes, picture quality) is measured as the
        decoder would draw it: its picture coded and decoded, the coefficients fitted against the decoded modes and
        rounded to whole steps."""
        if isinstance(current, AppearanceModel):
            drawn = [current.texture(np.round(current.coefficients(_resized(t, current.size[0]))))
                     for _, _, t in measured]
        else:
            drawn = [current] * len(measured)
        now_mse = np.mean([measure(d, f, p) for d, (f, p, _) in zip(drawn, measured)])
        counts = sorted({k for k in MODE_COUNTS if k <= self.max_modes} | {self.max_modes})
        qualities = PICTURE_QUALITIES[self.codec]
        middle = qualities[len(qualities) // 2]
        models, textures, candidates = {}, {}, []

        def measured_candidate(size, k, scale, quality):
            sub = AppearanceModel(models[size].mean, models[size].modes[:k], self.convention)
            message, decoded = self._coded(sub, quality, scale)
            coeffs = np.stack([decoded.coefficients(t) for t in textures[size]])
            mse = np.mean([measure(decoded.texture(np.round(c)), f, p) for (f, p, _), c in zip(measured, coeffs)])
            gain = 10.0 * np.log10(now_mse / max(mse, 1e-6))
            bits = _entropy_bits(_gated(coeffs)) * k if k else 0.0
            rate = 8.0 * (self.models_bytes + len(encode_packet(message).data)) / max(AMORTISE_S, self.elapsed_s)
            candidates.append((size, k, scale, quality, round(float(gain), 3), round(float(rate + bits * self.fps), 1)))

        # greedy, as the tracker's search: each size, number of modes and mode scale at the middle quality, then
        # the other qualities for the best of them that fits the budget
        for size in SIZES:
            models[size] = self._model(size, train, self.max_modes)
            textures[size] = [_resized(t, size) for _, _, t in measured]
            for k in counts:
                for scale in (MODE_SCALES if k else (1,)):
                    if k <= models[size].n_modes and size % scale == 0 and size // scale >= MIN_MODE_TILE:
                        measured_candidate(size, k, scale, middle)
        fits = [c for c in candidates if c[5] <= self.budget_bps]
        if fits:
            size, k, scale = best(fits)[:3]
            for quality in qualities:
                if quality != middle:
                    measured_candidate(size, k, scale, quality)
        fits = [c for c in candidates if c[5] <= self.budget_bps and c[4] >= MIN_GAIN_DB]
        if not fits:
            return AppearanceChoice(0, 0, 0, 0, 0.0, 0.0, tuple(candidates))
        return AppearanceChoice(*best(fits), tuple(candidates))

    def run(self, current, measure) -> tuple[LearnedModel | None, AppearanceChoice]:
        """(the chosen model, learnt from the whole sample and compressed - None when no candidate beats what is
        drawn now by MIN_GAIN_DB within the budget -, the choice)."""
        mask = normaliser((LEARN_SIZE, LEARN_SIZE), convention=self.convention).mask
        textures = [fill_around(v, mask) for v in self.textures]
        choice = self.choose(current, measure, textures[:self.n_train],
                             [(f, p, fill_around(v, mask)) for f, p, v in self.measured])
        if not choice.size:
            return None, choice
        message, decoded = self._coded(self._model(choice.size, textures, choice.n_modes), choice.quality,
                                       choice.mode_scale)
        return LearnedModel(message, decoded, choice), choice


class LearningProcess:
    """Runs `learn_elsewhere` jobs, one at a time, each in a fresh process (encoder.appearance_worker) at the
    lowest priority, so that a learning takes nothing from the frame loop but a share of the CPUs; `submit`
    returns a Future of its result."""

    def __init__(self):
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="appearance")   # waits on the process's pipes
        self._proc: subprocess.Popen | None = None

    def submit(self, function, *args) -> Future:
        return self._pool.submit(self._run, pickle.dumps((function, args), protocol=pickle.HIGHEST_PROTOCOL))

    def _run(self, job: bytes):
        from encoder.appearance_worker import LAUNCH
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self._proc = subprocess.Popen([sys.executable, "-c", LAUNCH], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      env=env)
        out, _ = self._proc.communicate(job)
        if self._proc.returncode != 0 or not out:
            raise RuntimeError(f"the appearance learning process ended with status {self._proc.returncode}")
        ok, result = pickle.loads(out)
        if not ok:
            raise RuntimeError(f"the appearance learning failed: {result}")
        return result

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()                        # a learning still running is of no use any more
        self._pool.shutdown(wait=wait, cancel_futures=cancel_futures)


def learn_elsewhere(learning: Learning, current, frame_size, shape, base_texture, scene):
    """`learning.run` in another process, measured by an analysis-by-synthesis of its own that draws what the
    decoder draws (the one-time texture `base_texture`, the `scene` (image, mesh) behind the face, or None)."""
    from encoder.analysis_by_synthesis import AnalysisBySynthesis
    analysis = AnalysisBySynthesis(*frame_size, shape, base_texture)
    try:
        if scene is not None:
            analysis.set_scene(*scene)
        return learning.run(current, analysis.mse_with)
    finally:
        analysis.close()


def _resized(texture: np.ndarray, size: int) -> np.ndarray:
    """A learning texture at `size` (area-averaged: as if cut from the frame at that size)."""
    if texture.shape[0] == size:
        return texture
    return cv2.resize(texture, (size, size), interpolation=cv2.INTER_AREA)
