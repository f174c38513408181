"""How far appearance in the stream could take the face: a loopback run's decoded geometry replayed with textures
the encoder could send, each frame's face drawn over the source itself and measured over the filled outline of
the model (issue 15's face region, mouth opening and eyes included). Oracle figures, uncoded: what no coding of
that kind of appearance can beat, to weigh an appearance scheme before building it.

The textures are the frame's own, extracted at the decoded geometry in standard texture space (paper Sec. VI.A's
texture mapping at the size asked for; `common.warp.extract_texture`), so every row is something the encoder
could compute. The rows:

  * held: the first decoded frame's texture, drawn for the whole run (a one-time texture);
  * refreshed every N frames: the frame's own texture, sent again every N frames and held in between;
  * PCA, K modes: the statistical texture model of Eq. (1), x = x-bar + X xi, learnt from the frames of the
    first `train_s` seconds, each later frame drawn with its least-squares coefficients xi (Eq. 8): a person's
    appearance model with perfect, unquantised coefficients, measured on the frames it did not learn from;
  * held + RxR correction: the held texture plus the frame's difference to it low-passed to RxR texels (how much
    of the change is shading);
  * through AV1: the frame's own texture every N frames coded as one low-delay AV1 video in texture space at QP q
    (protocol.scene_video's chain: no motion is left to code there), drawn as decoded; with its bit rate (the key
    frame apart). Coded, not an oracle: what sending the texture itself costs.

`python -m demo ceiling RUN` prints the table for the run folder of `demo loopback --out RUN`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.errors import InputError
from common.projection import FaceShape
from common.quality import outline_mask, psnr_from_mse, residual_energy
from common.warp import extract_texture
from demo.loopback_report import recorded_shape
from encoder.appearance_capture import pca

DEFAULT_SIZE = 96               # the appearance model's usual texture size (encoder.appearance_capture)
DEFAULT_EVERY = (1, 6, 24, 96)
DEFAULT_MODES = (2, 8, 32)
DEFAULT_TRAIN_S = 10.0
DEFAULT_LOWPASS = (8, 16)


@dataclass
class Replay:
    """The decoded frames of a run that showed a face, in source order: the source image, the projected
    vertices and depth of the decoded parameters, the face's filled outline, and the frame's own texture."""

    images: list                # RGB uint8 (H, W, 3) each
    vertices: list              # (113, 2) each
    depth: list                 # (113,) each
    masks: list                 # (H, W) bool each
    textures: np.ndarray        # (N, S, S, 3) float32
    fps: float
    size: tuple[int, int]       # (W, H)

    def __len__(self) -> int:
        return len(self.images)


def run_input(run: Path) -> Path:
    """The video a loopback run read: its report's input when that is a file, else the embedded default's
    video.avi beside the report."""
    try:
        report = json.loads((run / "report.json").read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{run} holds no readable report.json of a loopback run ({e})") from None
    named = Path(str(report.get("input", "")))
    for candidate in (named, run / named, run / "video.avi"):
        if candidate.is_file():
            return candidate
    raise InputError(f"the video of {run} is gone ({report.get('input')!r}): give it with --video")


def load(run: str | Path, video: str | Path | None = None, size: int = DEFAULT_SIZE,
         max_frames: int | None = None) -> Replay:
    """The Replay of a `demo loopback --out RUN` folder (its work/sent.npz and work/decoded.npz)."""
    from encoder.sources import SourceError, open_source
    run = Path(run)
    try:
        sent = np.load(run / "work" / "sent.npz", allow_pickle=False)
        dec = np.load(run / "work" / "decoded.npz", allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{run} holds no loopback records (work/sent.npz, work/decoded.npz): {e}") from None
    shape = recorded_shape(sent)
    w, h = (int(x) for x in sent["image_size"])
    src_of = dict(zip(sent["seq"].tolist(), sent["source_index"].tolist()))
    wanted = {}                                   # source index -> decoded parameters (the face drawn)
    for s, p in zip(dec["seq"].tolist(), np.asarray(dec["params"], float)):
        if s in src_of and np.all(np.isfinite(p)):
            wanted.setdefault(int(src_of[s]), p)
    order = sorted(wanted)[:max_frames]
    if not order:
        raise InputError(f"{run}: the decoder drew no face")
    try:
        source = open_source(str(video) if video is not None else str(run_input(run)))
    except SourceError as e:
        raise InputError(str(e)) from None
    images, params = [], []
    todo = iter(order)
    want = next(todo)
    with source:
        for j, image in enumerate(source):
            if j < want:
                continue
            if image.shape[:2] != (h, w):
                raise InputError(f"the video's frames are {image.shape[1]}x{image.shape[0]}, the run's {w}x{h}")
            images.append(image)
            params.append(wanted[want])
            want = next(todo, None)
            if want is None:
                break
    if not images:
        raise InputError("the video holds none of the run's frames")
    return replay_of(images, params, shape, float(sent["fps"]), size)


def replay_of(images, params, shape: FaceShape, fps: float, size: int = DEFAULT_SIZE) -> Replay:
    """The Replay of source `images` (RGB uint8, one size) with the face at `params` (p', Eq. 6) each."""
    h, w = images[0].shape[:2]
    outline = shape.model.used_vertices()
    vertices, depth, masks, textures = [], [], [], []
    for image, p in zip(images, params):
        v, z = shape.project_with_depth(p, w, h)
        vertices.append(v)
        depth.append(z)
        masks.append(outline_mask(v, outline, (h, w)))
        textures.append(extract_texture(image, v, (size, size))[0].astype(np.float32))
    return Replay(list(images), vertices, depth, masks, np.stack(textures), float(fps), (w, h))


class _Drawer:
    """Each frame's face drawn with a given texture over the source itself; the squared error over the outline
    summed for the frames asked for."""

    def __init__(self, replay: Replay):
        from common.renderer import Renderer
        self.replay = replay
        self.renderer = Renderer(*replay.size)

    def psnr(self, texture_of, frames=None) -> float:
        """PSNR over the outline of the frames `frames` (default all) drawn with `texture_of(k)` (float)."""
        r = self.replay
        sse = n = 0.0
        for k in range(len(r)) if frames is None else frames:
            self.renderer.set_texture(np.clip(np.rint(texture_of(k)), 0, 255).astype(np.uint8))
            drawn, _ = self.renderer.render(r.vertices[k], r.depth[k], background=r.images[k])
            m = r.masks[k]
            if m.any():
                count = float(np.count_nonzero(m))
                sse += residual_energy(r.images[k], drawn, m) * count
                n += count
        return psnr_from_mse(sse / n) if n else float("nan")

    def close(self) -> None:
        self.renderer.release()


def through_av1(textures: np.ndarray, every: int, qp: int) -> tuple[np.ndarray, int, int]:
    """Every `every`-th texture coded in turn as one low-delay AV1 chain at `qp` (protocol.scene_video), each
    decoded one held until the next: (the textures drawn (N, S, S, 3), key frame bytes, bytes of the rest)."""
    from protocol.scene_video import SceneChainEncoder
    n, size = len(textures), textures.shape[1]
    chain = SceneChainEncoder(size, size, qp)
    drawn = np.empty_like(textures)
    try:
        for k in range(0, n, every):
            _, decoded = chain.encode(np.clip(np.rint(textures[k]), 0, 255).astype(np.uint8))
            drawn[k:k + every] = decoded
    finally:
        chain.close()
    return drawn, chain.key_bytes, chain.bytes - chain.key_bytes


def ceilings(replay: Replay, every=DEFAULT_EVERY, modes=DEFAULT_MODES, train_s: float = DEFAULT_TRAIN_S,
             lowpass=DEFAULT_LOWPASS, av1=()) -> list[tuple[str, float]]:
    """(what was drawn, face PSNR over the outline in dB) for each row of the module's list; `av1`: (N, QP)
    pairs to code through AV1."""
    t = replay.textures
    n, size = len(replay), t.shape[1]
    drawer = _Drawer(replay)
    rows = []
    try:
        rows.append(("held: the first frame's texture", drawer.psnr(lambda k: t[0])))
        for e in every:
            rows.append((f"the frame's own texture every {e} frames", drawer.psnr(lambda k, e=e: t[k - k % e])))
        n_train = min(n - 1, max(2, int(round(train_s * replay.fps))))
        later = range(n_train, n)
        rows.append((f"held, on the frames after the first {n_train}", drawer.psnr(lambda k: t[0], later)))
        for k_modes in modes:
            if k_modes >= n_train:
                continue
            mean, basis, _ = pca(t[:n_train].reshape(n_train, -1).astype(np.float64), k_modes)

            def model_texture(k, mean=mean, basis=basis):
                c = basis @ (t[k].reshape(-1) - mean)                    # Eq. 8 (orthonormal modes)
                return (mean + c @ basis).reshape(t[k].shape)
            rows.append((f"PCA of the first {n_train} frames, {k_modes} modes, on the frames after them",
                         drawer.psnr(model_texture, later)))
        for r in lowpass:
            if r >= size:
                continue

            def corrected(k, r=r):
                low = cv2.resize(t[k] - t[0], (r, r), interpolation=cv2.INTER_AREA)
                return t[0] + cv2.resize(low, (size, size), interpolation=cv2.INTER_LINEAR)
            rows.append((f"held + the frame's difference low-passed to {r}x{r} texels", drawer.psnr(corrected)))
        seconds = n / replay.fps
        for e, qp in av1:
            drawn, key, rest = through_av1(t, e, qp)
            rows.append((f"the frame's own texture every {e} frames through AV1 at QP {qp}: "
                         f"{8 * rest / seconds:.0f} bit/s (key frame {key} B)", drawer.psnr(lambda k: drawn[k])))
    finally:
        drawer.close()
    return rows
