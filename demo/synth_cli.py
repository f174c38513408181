"""`python -m demo synth`: a synthetic test sequence with exact ground truth (Sec. VIII) from a face photo:
DIR/video.avi (lossless FFV1) and DIR/truth.npz (contract layout, ARCHITECTURE.md). `--scene NAME`: one of
demo.synthetic_world's scenes of the world in front of the camera (issue 17 item 3) instead, with
DIR/scene.npz beside (per frame: visible, present, occluded, gain; the stranger's rows).
"""
from __future__ import annotations

import os
import sys

import numpy as np

from common.cli import ArgumentParser, InputError, run

PROG = "python -m demo synth"


def _parser() -> ArgumentParser:
    from demo.synthetic import MOTIONS
    from demo.synthetic_world import SCENES

    p = ArgumentParser(prog=PROG, description="Fit the Candide model to a face photo, animate it with a seeded "
                       "semi-random motion and render it on black (the paper's Sec. VIII synthetic ground truth).")
    p.add_argument("--face", metavar="IMAGE", help="face photo (any format OpenCV reads); needed without --scene")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder: video.avi and truth.npz")
    p.add_argument("--scene", choices=SCENES, help="the world in front of the camera: two-faces (a stranger in view, "
                   "the person away and back), absent (away half of the time), occlusion (a hand over the mouth), "
                   "lighting (a lasting change of the light); the person is --face or the astronaut")
    p.add_argument("--frames", type=int, default=None, help="number of frames (default 120; a scene: its own)")
    p.add_argument("--size", type=int, default=512, help="frame width and height in pixels (default 512)")
    p.add_argument("--fps", type=float, default=25.0, help="frame rate (default 25)")
    p.add_argument("--seed", type=int, default=0, help="motion seed: same seed, same truth bytes (default 0)")
    p.add_argument("--motion", choices=MOTIONS, default="gentle",
                   help="gentle: rotations within +-0.25 rad, speech-like AUs; fast: turns up to +-0.4 rad and "
                        "jumps of about 10 px a frame")
    return p


def read_face(path: str) -> np.ndarray:
    """The photo as RGB uint8; InputError when it is missing or unreadable."""
    import cv2

    if not os.path.exists(path):
        raise InputError(f"no such face image: {path}")
    if os.path.isdir(path):
        raise InputError(f"face image is a folder, not an image: {path}")
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None or image.size == 0:
        raise InputError(f"cannot read an image from {path}")
    return np.ascontiguousarray(image[:, :, ::-1])


def prepare_out(path: str) -> None:
    """Create the output folder and check it is writable; InputError otherwise."""
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, ".write-test")
        with open(probe, "wb"):
            pass
        os.remove(probe)
    except OSError as e:
        raise InputError(f"cannot write to output folder {path}: {e.strerror or e}") from None


def write_video(path: str, frames, fps: float, size: int) -> int:
    """Lossless FFV1 in AVI through OpenCV (BGR frames); returns the number of frames written."""
    import cv2

    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"FFV1"), float(fps), (size, size))
    if not writer.isOpened():
        raise InputError(f"cannot open an FFV1 video writer for {path}")
    n = 0
    try:
        for frame in frames:
            writer.write(np.ascontiguousarray(frame[:, :, ::-1]))
            n += 1
    finally:
        writer.release()
    return n


def write_scene(args, face) -> int:
    """`--scene`: demo.synthetic_world's scene -> DIR/video.avi, DIR/truth.npz (the person), DIR/scene.npz."""
    from common.renderer import RendererError
    from demo.synthetic import FaceNotFound
    from demo.synthetic_world import make_world

    try:
        world = make_world(args.scene, args.frames, args.size, args.fps, args.seed, face)
    except FaceNotFound:
        raise InputError(f"no face found in {args.face}") from None
    except RendererError as e:
        raise InputError(str(e)) from None
    video, truth = os.path.join(args.out, "video.avi"), os.path.join(args.out, "truth.npz")
    n = write_video(video, world.frames, args.fps, args.size)
    world.truth.save(truth)
    world.save_scene(os.path.join(args.out, "scene.npz"))
    print(f"{PROG}: {n} frames {args.size}x{args.size} at {args.fps:g} fps (scene {args.scene}, seed {args.seed}) -> "
          f"{video}, {truth}, {os.path.join(args.out, 'scene.npz')}; the person in view in {int(world.present.sum())}, "
          f"hand over the mouth in {int(world.occluded.sum())}")
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.face is None and args.scene is None:
        raise InputError("--face IMAGE is needed (or --scene NAME)")
    if args.scene is not None and args.motion != "gentle":
        raise InputError("--motion does not go with --scene (the scenes move gently)")
    if args.frames is None and args.scene is None:
        args.frames = 120
    if args.frames is not None and args.frames < 1:
        raise InputError(f"--frames must be at least 1, got {args.frames}")
    if not 64 <= args.size <= 4096:
        raise InputError(f"--size must be between 64 and 4096, got {args.size}")
    if not 0 < args.fps <= 1000:
        raise InputError(f"--fps must be positive, got {args.fps}")
    face = read_face(args.face) if args.face is not None else None
    prepare_out(args.out)
    if args.scene is not None:
        return write_scene(args, face)

    from common.param_file import ParamFileError
    from common.renderer import RendererError
    from demo.synthetic import FaceNotFound, make_sequence

    try:
        seq = make_sequence(face, args.frames, args.size, args.fps, args.seed, args.motion)
    except FaceNotFound:
        raise InputError(f"no face found in {args.face}") from None
    try:
        video = os.path.join(args.out, "video.avi")
        truth = os.path.join(args.out, "truth.npz")
        n = write_video(video, seq.frames, args.fps, args.size)
        seq.truth.save(truth)
    except RendererError as e:
        raise InputError(str(e)) from None
    except ParamFileError as e:
        raise InputError(str(e)) from None
    finally:
        seq.close()
    fit = seq.source.fit
    print(f"{PROG}: {n} frames {args.size}x{args.size} at {args.fps:g} fps ({args.motion}, seed {args.seed}) -> "
          f"{video}, {truth}; landmark fit residual {fit.residual_px:.2f} px "
          f"(rx {fit.params.rx:+.3f} ry {fit.params.ry:+.3f} rz {fit.params.rz:+.3f} in the photo)")
    return 0


if __name__ == "__main__":
    sys.exit(run(main, prog=PROG))
