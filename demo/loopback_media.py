"""What the loopback shows: a side-by-side video (source | decoded | residual), the same panels for a few frames
spread evenly over the run as one still picture, and PNG plots - parameter tracks against the truth like the
paper's Fig. 12, the latency histogram, bits per frame, PSNR per frame.

The residual panel is |source - decoded| over the whole frame (the scene around the face is part of the
picture, issue 16), amplified RESIDUAL_GAIN times (black: equal), the face region's outline in grey; the decoded
panel names the frame's PSNR, whole and over the face region.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from common.quality import psnr
from decoder.sink import VideoFile

RESIDUAL_GAIN = 8
GLOBALS = ("rx", "ry", "rz", "scale", "tx", "ty")


def residual_image(source: np.ndarray, decoded: np.ndarray, mask: np.ndarray) -> np.ndarray:
    d = cv2.absdiff(source, decoded).astype(np.uint16) * RESIDUAL_GAIN
    out = np.minimum(d, 255).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, (96, 96, 96), 1)
    return out


def _label(panel: np.ndarray, text: str) -> None:
    scale = max(0.4, panel.shape[0] / 700.0)
    cv2.putText(panel, text, (8, int(24 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                max(1, int(round(2 * scale))), cv2.LINE_AA)


def side_by_side(source: np.ndarray, decoded: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """One frame's source | decoded | residual, labelled with the frame's PSNR, whole and over the face
    region `mask` (RGB uint8, three frames wide)."""
    panels = [source.copy(), decoded.copy(), residual_image(source, decoded, mask)]
    quality = f"decoded: frame {min(psnr(source, decoded), 99.0):.1f} dB"
    if mask.any():
        quality += f", face {min(psnr(source, decoded, mask), 99.0):.1f} dB"
    for p, text in zip(panels, ("source", quality, f"residual x{RESIDUAL_GAIN}")):
        _label(p, text)
    return np.concatenate(panels, axis=1)


class SideBySide:
    """Writes source | decoded | residual frames to a video; an .mp4 is H.264 (decoder.sink.VideoFile:
    yuv420p, faststart), which plays everywhere."""

    def __init__(self, path: str, fps: float):
        self.path = str(path)
        self._video = VideoFile(self.path, fps)

    def write(self, source: np.ndarray, decoded: np.ndarray, mask: np.ndarray) -> None:
        self._video.write(side_by_side(source, decoded, mask))

    def close(self) -> None:
        self._video.close()


class Stills:
    """`count` of the `total` frames a run compares, spread evenly and chosen before any is seen (the middle
    of each of `count` equal spans: no picking of good or bad ones), as the side-by-side video's panels
    stacked in one picture (`close` writes it; JPEG or PNG by the name)."""

    def __init__(self, path: str, total: int, count: int):
        if count < 1:
            raise ValueError(f"need at least one still, got {count}")
        self.path = str(path)
        self.chosen = sorted({min(total - 1, int((k + 0.5) * total / count)) for k in range(count)}) \
            if total > 0 else []
        self._seen = 0
        self._rows: list[np.ndarray] = []

    def write(self, source: np.ndarray, decoded: np.ndarray, mask: np.ndarray) -> None:
        if self._seen in self.chosen:
            self._rows.append(side_by_side(source, decoded, mask))
        self._seen += 1

    def close(self) -> bool:
        """Writes the picture; False when no chosen frame came (nothing written)."""
        if not self._rows:
            return False
        image = cv2.cvtColor(np.concatenate(self._rows, axis=0), cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(self.path, image, [cv2.IMWRITE_JPEG_QUALITY, 90]):
            raise OSError(f"cannot write {self.path}")
        return True


# ------------------------------------------------------------------------------------------------ plots

def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_parameters(series, path: str) -> None:
    """rx, ry, rz (degrees), scale, tx, ty (model units) against the frame number: the decoded track solid,
    the truth dotted where it exists (the paper's Fig. 12)."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    x = series.source_index
    for ax, name in zip(axes.T.ravel(), GLOBALS):
        k = 180.0 / math.pi if name.startswith("r") else 1.0
        if name in series.names:
            ax.plot(x, series.decoded_params[:, series.names.index(name)] * k, "-", color="C0", lw=1.4,
                    label="decoded (estimated)")
        if series.truth is not None and name in series.truth_names:
            ax.plot(x, series.truth[:, series.truth_names.index(name)] * k, ":", color="k", lw=1.4, label="truth")
        ax.set_ylabel(f"{name} ({'deg' if name.startswith('r') else 'model units' if name[0] == 't' else ''})")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("source frame")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle("Global parameters: estimated (solid) against truth (dotted)" if series.truth is not None
                 else "Global parameters as decoded")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_latency(series, report: dict, path: str, targets: dict) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    v = series.latency_ms[np.isfinite(series.latency_ms)]
    if v.size:
        ax.hist(v, bins=min(60, max(10, v.size // 5)), color="C0", alpha=0.8)
    lat = report["latency_ms"]
    for q, style in (("p50", "-"), ("p99", "--")):
        ax.axvline(lat[q], color="C1", ls=style, label=f"{q} {lat[q]:.2f} ms")
    ax.axvline(targets["latency_p50_ms"], color="C2", ls="-", alpha=0.6, label=f"target p50 {targets['latency_p50_ms']:g} ms")
    ax.axvline(targets["latency_p99_ms"], color="C2", ls="--", alpha=0.6, label=f"target p99 {targets['latency_p99_ms']:g} ms")
    ax.set_xlabel("capture -> decoder frame rendered (ms)")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    ax.set_title("Latency")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_bits(series, report: dict, path: str) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4))
    x = series.seq
    ax.bar(x[~series.intra], series.coded_bits[~series.intra], width=1.0, color="C0", label="predicted")
    ax.bar(x[series.intra], series.coded_bits[series.intra], width=1.0, color="C3", label="intra")
    mean = series.coded_bits.mean() if series.coded_bits.size else 0.0
    ax.axhline(mean, color="k", lw=1, ls="--", label=f"mean {mean:.1f} bit/frame = {report['bitrate_bps']:.0f} bit/s")
    for s in series.refresh_seq:
        ax.axvline(s + 0.5, color="C2", lw=1, alpha=0.7)
    ax.set_xlabel("frame (sequence number)")
    ax.set_ylabel("coded bits")
    ax.set_title("Bits per frame (entropy-coded parameters)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_psnr(series, path: str) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(series.seq, series.decoder_psnr, "-", color="C0", lw=1.6, label="decoder output vs source")
    ax.plot(series.seq, series.encoder_psnr, ":", color="C3", lw=1.6, label="encoder prediction (analysis-by-synthesis)")
    if series.threshold_db:
        ax.axhline(series.threshold_db, color="k", ls="--", lw=1, label=f"learnt threshold {series.threshold_db:.1f} dB")
    for s in series.refresh_seq:
        ax.axvline(s + 0.5, color="C2", lw=1, alpha=0.7)
    ax.set_xlabel("frame (sequence number)")
    ax.set_ylabel("face-region PSNR (dB)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_plots(series, report: dict, folder, targets: dict) -> dict:
    """All plots into `folder`; {name: path}."""
    import os
    paths = {k: os.path.join(folder, f"{k}.png") for k in ("parameters", "latency", "bits", "psnr")}
    plot_parameters(series, paths["parameters"])
    plot_latency(series, report, paths["latency"], targets)
    plot_bits(series, report, paths["bits"])
    plot_psnr(series, paths["psnr"])
    return paths
