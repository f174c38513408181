"""`python -m encoder track INPUT --out params.npz`: run the AAM tracker over a video and write the parameters.

The command line of ARCHITECTURE.md around encoder.tracker (Sec. IV-VII); `--every K` is Sec. VII's
every-third-frame test, `--init-from` replaces the automatic initialisation with frame 0 of a truth file.
"""
from __future__ import annotations

import itertools
import os
import sys

import numpy as np
from tqdm import tqdm

from common.cli import ArgumentParser, InputError
from common.param_file import ParamTrack
from common.params import PAPER_AUS
from encoder.sources import open_source
from encoder.texture_model import MODE_CHOICES
from encoder.tracker import AamTracker
from encoder.tracker_config import NORMALISED_SIZES, TrackerConfig, load_initial_fit, parse_aus

NO_FACE_SECONDS = 10.0   # give up when no face has been found for enrolment in this much video


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size must look like 40x42, got {text!r}") from None
    if (w, h) not in NORMALISED_SIZES:
        raise InputError(f"--size must be one of {', '.join(f'{a}x{b}' for a, b in NORMALISED_SIZES)}")
    return w, h


def track_frames(frames, tracker: AamTracker, every: int = 1, progress=None,
                 no_face_frames: int | None = None) -> ParamTrack:
    """Track every `every`-th frame of the iterable `frames` (the tracker is told the kept frame rate, so
    its enrolment window is the first second); returns the contract ParamTrack with the tracker's
    iterations, error, lost and ms. Enrolment-window rows get their final fits. Raises
    InputError when no face is found for enrolment (within `no_face_frames` kept frames, or at all)."""
    every = max(1, int(every))
    rows, kept = [], 0
    try:
        for i, frame in enumerate(frames):
            if i % every:
                continue
            kept += 1
            rows.append(tracker.track(frame))
            if progress is not None:
                progress.update(1)
            if not tracker.enrolled and no_face_frames is not None and kept >= no_face_frames \
                    and not tracker.collecting:
                raise InputError(f"no face found in the first {kept} frames")
    except KeyboardInterrupt:
        if not rows:
            raise
    if not rows:
        raise InputError("the input has no frames")
    tracker.finish()
    if not tracker.enrolled:
        raise InputError(f"no face found in {kept} frames")
    for k, final in zip(tracker.enrolment_indices, tracker.enrolment_results):   # k: the k-th track() call
        old = rows[k]
        final.iterations, final.ms = old.iterations, old.ms
        rows[k] = final
    names = list(tracker.names)
    # frames before the face was first found carry the first fit's pose, flagged lost
    first_good = next((r for r in rows if not r.lost and not r.enrolling), rows[0])
    params = np.array([r.params.vector() if r.params.au_names == tracker.au_names else
                       r.params.with_aus(tracker.au_names).vector() for r in rows])
    vertices = np.array([r.vertices for r in rows])
    for k, r in enumerate(rows):
        if r.enrolling and r.lost:
            params[k] = first_good.params.vector()
            vertices[k] = first_good.vertices
    return ParamTrack(names, params, list(tracker.su_names), np.asarray(tracker.sigma, float), vertices,
                      tuple(tracker.frame_size), tracker.fps,
                      {"iterations": np.array([r.iterations for r in rows], np.int64),
                       "error": np.array([r.error for r in rows], float),
                       "lost": np.array([r.lost for r in rows], bool),
                       "ms": np.array([r.ms for r in rows], float)})


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="python -m encoder track",
                       description="Track a face with the Candide-3 AAM (Ahlberg & Forchheimer 2003) and write "
                                   "its parameters per frame.")
    p.add_argument("input", help="video file, folder of images, or camera:N")
    p.add_argument("--out", required=True, help="parameter file to write (.npz, contract layout)")
    p.add_argument("--init-from", metavar="TRUTH", help="initialise from frame 0 of this parameter file "
                   "(pose, AUs, sigma) instead of the automatic detection; no later frame is read")
    p.add_argument("--no-motion-estimation", action="store_true", help="turn Sec. VII's block matcher off")
    p.add_argument("--every", type=int, default=1, metavar="K", help="track only every K-th frame")
    p.add_argument("--modes", type=int, default=10, choices=MODE_CHOICES, help="texture modes (default 10)")
    p.add_argument("--size", default="40x42", help="normalised image: 40x42 (default), 80x84, 160x168")
    p.add_argument("--grey", action="store_true", help="grey texture modes instead of RGB")
    p.add_argument("--aus", default=",".join(PAPER_AUS), help="comma-separated AUs to track "
                   "(default: the paper's six)")
    p.add_argument("--max-iterations", type=int, default=20, help="iteration cap per frame (default 20)")
    p.add_argument("--frames", type=int, default=None, help="stop after this many input frames")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    if args.every < 1:
        raise InputError("--every must be at least 1")
    size = parse_size(args.size)
    aus = parse_aus(args.aus)
    if args.max_iterations < 1:
        raise InputError("--max-iterations must be at least 1")
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir) or not os.access(out_dir, os.W_OK) or os.path.isdir(args.out):
        raise InputError(f"cannot write {args.out}")
    source = open_source(args.input)
    with source:
        init = load_initial_fit(args.init_from, source.size) if args.init_from else None
        config = TrackerConfig(au_names=aus, size=size, colour=not args.grey, n_modes=args.modes,
                               motion_estimation=not args.no_motion_estimation,
                               max_iterations=args.max_iterations)
        tracker = AamTracker(config, source.size, source.fps / args.every, init)   # kept frames per second
        frames = source
        total = source.frame_count
        if args.frames is not None:
            frames = itertools.islice(source, max(0, args.frames))
            total = args.frames if total is None else min(total, args.frames)
        progress = None
        if not args.quiet and source.frame_count is not None:
            progress = tqdm(total=-(-total // args.every) if total else None, unit="frame",
                            desc="track", file=sys.stderr, leave=False)
        try:
            track = track_frames(frames, tracker, args.every, progress,
                                 no_face_frames=int(NO_FACE_SECONDS * source.fps / args.every))
        finally:
            if progress is not None:
                progress.close()
    track.save(args.out)
    lost = int(track.tracker["lost"].sum())
    ms = track.tracker["ms"]
    sys.stderr.write(f"tracked {len(track)} frames: {lost} lost, median {np.median(ms):.2f} ms/frame, "
                     f"mean {np.mean(track.tracker['iterations']):.2f} iterations; wrote {args.out}\n")
    return 0
