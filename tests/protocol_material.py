"""Shared material of the protocol tests (tests/protocol) and the decoder's receiving tests: session descriptions,
random walks of quantised parameters, coded frames streams with the encoder's own account of every frame, a coded
random walk one frame per message (`coded_walk`), and envelope resealing."""
from __future__ import annotations

import bisect
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

from common.params import PAPER_AUS
from protocol.messages import HEADER, FramesMessage, InfoMessage, StatsMessage, encode_message
from protocol.parameter_coder import CodedFrame, DecodedEntry, FrameKind, ParameterDecoder, ParameterEncoder

T0 = 1_700_000_000_000_000_000           # the sessions' first capture time (Unix ns)
FRAME_NS = 40_000_000                    # at 25 fps


def make_info(aus=PAPER_AUS, period=10, predictor=5, epoch=0x1234, fps=25.0, first_capture_ns=T0,
              **kw) -> InfoMessage:
    """A 512x512 session description for the shipped model with the default quantiser."""
    return InfoMessage.create(aus, (512, 512), fps, intra_period=period, epoch=epoch, predictor=predictor,
                              first_capture_ns=first_capture_ns, **kw)


def walk(rng: np.random.Generator, n: int, info: InfoMessage, scale: float = 3.0, jumps: float = 0.0) -> list:
    """A random walk of quantised vectors within the limits, with occasional large jumps."""
    lim = info.quantiser.limits
    q = np.zeros(info.n_coded, np.int64)
    out = []
    for _ in range(n):
        q = q + np.rint(rng.normal(size=q.shape) * scale).astype(np.int64)
        if jumps and rng.random() < jumps:
            q[rng.integers(len(q))] = rng.integers(-lim.min(), lim.min() + 1)
        q = np.clip(q, -lim, lim)
        out.append(q.copy())
    return out


@dataclass
class Stream:
    """A coded session: its messages in order and, per frame, what the encoder coded (q None: face lost), the
    capture time it was given and the encoder's CodedFrame (kind, and the capture time a decoder will have)."""

    info: InfoMessage
    messages: list = field(default_factory=list)
    q: list = field(default_factory=list)
    capture_in: list = field(default_factory=list)
    coded: list[CodedFrame] = field(default_factory=list)
    starts: list = field(default_factory=list)      # each message's first frame index
    reports: list = field(default_factory=list)     # the encoder's report each message carries (None: none)
    report_bytes: list = field(default_factory=list)   # ... its bytes there, as the encoder counts them

    def frames_of(self, i: int) -> range:
        """The frame indices (into q, coded) of message i."""
        return range(self.starts[i], self.starts[i] + self.messages[i].count)

    def message_of(self, seq: int) -> int:
        """The index of the message holding frame `seq` (counted from the stream's first frame)."""
        k = (seq - self.coded[0].seq) & 0xFFFFFFFF
        if k >= len(self.coded):
            raise IndexError(seq)
        return bisect.bisect_right(self.starts, k) - 1


def code(info: InfoMessage, qs, bundle: int = 1, capture=None, flush_after=(), requests=(),
         encoder: ParameterEncoder | None = None, reports=None) -> Stream:
    """Code the rows `qs` (None: face lost) at capture times `capture` (default: on time from info's first
    capture time), flushing every `bundle` frames and after the frame indices in `flush_after`, asking for
    an intra frame before the indices in `requests`; the last message is flushed too. `reports`: {frame index:
    the encoder's report the message that frame closes carries} (a frame that closes none: the next one)."""
    reports, waiting = dict(reports or {}), None
    enc = encoder or ParameterEncoder(info, bundle)
    out = Stream(info)
    flush_after, requests = set(flush_after), set(requests)
    for k, q in enumerate(qs):
        t = int(capture[k]) if capture is not None else info.first_capture_ns + k * int(round(info.frame_ns))
        if k in requests:
            enc.request_intra()
        out.coded.append(enc.add(q, t))
        out.q.append(None if q is None else np.asarray(q, np.int64))
        out.capture_in.append(t)
        waiting = reports.pop(k, waiting)
        if enc.full or k in flush_after or k == len(qs) - 1:
            out.messages.append(enc.flush(waiting))
            out.reports.append(waiting)
            out.report_bytes.append(enc.report_bytes)
            waiting = None
            out.starts.append(len(out.coded) - out.messages[-1].count)
    return out


def nominal_ns(info: InfoMessage, seq: int, kind: FrameKind, previous_ns: int | None) -> int | None:
    """Frame `seq`'s nominal capture time by README 'Capture time', written out apart from the coder: absolute
    (T0 + round(seq * 1e9/fps)) for an intra frame or frame 0, else the previous frame's time + round(1e9/fps)."""
    if kind is FrameKind.INTRA or seq == 0:
        return info.first_capture_ns + round(seq * (1e9 / info.fps))
    return None if previous_ns is None else previous_ns + round(1e9 / info.fps)


def a_report(seq: int, **values) -> StatsMessage:
    """An encoder's report of the frames up to `seq`: a second of them, all measured, unless `values` say
    otherwise."""
    fields = dict(seq=seq, frames=25, measured=25, lost=0, reinitialised=0, refreshed=0, psnr_mean_db=28.47,
                  psnr_min_db=24.91, ssim_mean=0.843, encoder_ms_p50=7.61, encoder_ms_max=19.52, iterations_mean=1.28)
    return StatsMessage(**{**fields, **values})


REPORT_FIELDS = ("seq", "frames", "measured", "lost", "reinitialised", "refreshed", "psnr_mean_db", "psnr_min_db",
                 "ssim_mean", "encoder_ms_p50", "encoder_ms_max", "iterations_mean", "scene", "appearance")


def report_fields(m) -> dict | None:
    """An encoder's report as the golden vectors list one a frames message carries (no check of its own: the
    message's covers it), or None."""
    return None if m is None else {name: getattr(m, name) for name in REPORT_FIELDS}


def place_and_decode(dec: ParameterDecoder, msg: FramesMessage, now: float | None = None) -> list[DecodedEntry] | None:
    """What a receiver does with one message in order: resolve its sequence number, decode it (None: unplaced)."""
    seq = dec.resolve(msg, now)
    return None if seq is None else dec.decode(msg, seq)


def reseal(data: bytes) -> bytes:
    """An edited envelope with its length field and CRC-32 made consistent again (to reach the payload checks)."""
    body = bytearray(data[:-4]) if len(data) >= HEADER.size + 4 else bytearray(data)
    if len(body) >= HEADER.size:
        struct.pack_into("<I", body, 6, len(body) - HEADER.size)
    return bytes(body) + struct.pack("<I", zlib.crc32(bytes(body)))


WALK_T0 = 1_000_000_000                  # coded_walk's frame 0 capture time (ns)


def coded_walk(aus, n, period, seed=0, sigma=0.01, epoch=None):
    """(info, info bytes, [(frames message bytes, dequantised parameters)] for n frames): a random walk of
    `sigma` per frame in every parameter, 64x48 at 25 fps, intra every `period` frames, no texture."""
    info = InfoMessage.create(tuple(aus), (64, 48), 25.0, intra_period=period, texture_size=(0, 0), epoch=epoch,
                              first_capture_ns=WALK_T0)
    enc = ParameterEncoder(info)
    rng = np.random.default_rng(seed)
    x = np.zeros(info.n_params)
    frames = []
    for i in range(n):
        x = x + rng.normal(0, sigma, x.shape)
        q = info.quantiser.quantise(x)
        enc.add(q, WALK_T0 + FRAME_NS * i)
        frames.append((encode_message(enc.flush()), info.quantiser.dequantise(q)))
    return info, encode_message(info), frames
