"""`python -m demo ceiling RUN`: how far appearance in the stream could take the face of a `demo loopback --out
RUN` run (demo.appearance_ceiling: oracle textures at the run's decoded geometry, uncoded; paper Sec. V.A and
VI.A)."""
from __future__ import annotations

import json

from common.cli import ArgumentParser, run
from common.errors import InputError
from demo import appearance_ceiling as ac

PROG = "python -m demo ceiling"


def _ints(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"{text!r}: expected whole numbers separated by commas, e.g. 1,6,24") from None
    if not values or min(values) < 1:
        raise InputError(f"{text!r}: expected whole numbers of at least 1, separated by commas")
    return values


def _pairs(text: str) -> tuple[tuple[int, int], ...]:
    """(N, QP) pairs from `N:QP,N:QP`."""
    pairs = []
    for part in (x.strip() for x in text.split(",") if x.strip()):
        n, _, qp = part.partition(":")
        try:
            pair = int(n), int(qp)
        except ValueError:
            raise InputError(f"--av1 {text!r}: expected N:QP pairs separated by commas, e.g. 24:40") from None
        if pair[0] < 1 or not 1 <= pair[1] <= 63:
            raise InputError(f"--av1 {part!r}: N is at least 1 and QP lies between 1 and 63")
        pairs.append(pair)
    return tuple(pairs)


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Replay a loopback run's decoded geometry with textures the encoder "
                       "could send (the frame's own, refreshed every N frames; a PCA of the first seconds with "
                       "perfect coefficients; low-passed corrections), each face drawn over the source itself, "
                       "and print the face PSNR over the model's filled outline: ceilings for appearance in the "
                       "stream, before any coding. Example: python -m demo loopback ../shared/data/franck.mp4 "
                       "--seconds 30 --no-video --out RUN && python -m demo ceiling RUN")
    p.add_argument("run", metavar="RUN", help="the folder of `demo loopback --out RUN`")
    p.add_argument("--video", default=None, metavar="FILE", help="the run's input, when it has moved")
    p.add_argument("--size", type=int, default=ac.DEFAULT_SIZE, metavar="S",
                   help=f"texture size S x S in standard texture space (default {ac.DEFAULT_SIZE})")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="only the first N decoded frames")
    p.add_argument("--every", default=",".join(map(str, ac.DEFAULT_EVERY)), metavar="N,N",
                   help="refresh periods in frames (default %(default)s)")
    p.add_argument("--modes", default=",".join(map(str, ac.DEFAULT_MODES)), metavar="K,K",
                   help="PCA sizes (default %(default)s)")
    p.add_argument("--train-s", type=float, default=ac.DEFAULT_TRAIN_S, metavar="S",
                   help=f"seconds the PCA learns from (default {ac.DEFAULT_TRAIN_S:g})")
    p.add_argument("--lowpass", default=",".join(map(str, ac.DEFAULT_LOWPASS)), metavar="R,R",
                   help="corrections low-passed to R x R texels (default %(default)s)")
    p.add_argument("--av1", default="", metavar="N:QP,N:QP",
                   help="also the frame's own texture every N frames coded as a low-delay AV1 video in texture space "
                        "at QP (1-63), with its bit rate, e.g. 24:40,24:30 (needs PyAV with SVT-AV1 and dav1d)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the rows as JSON")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if not 8 <= args.size <= 512:
        raise InputError(f"--size {args.size}: expected 8 to 512")
    if args.frames is not None and args.frames < 2:
        raise InputError(f"--frames {args.frames}: expected at least 2")
    if not args.train_s > 0:
        raise InputError(f"--train-s {args.train_s:g}: expected a positive number of seconds")
    every, modes, lowpass, av1 = _ints(args.every), _ints(args.modes), _ints(args.lowpass), _pairs(args.av1)
    if av1:
        from protocol import scene_video
        if not scene_video.available():
            raise InputError("--av1 needs PyAV with the SVT-AV1 encoder and the dav1d decoder")
    replay = ac.load(args.run, args.video, args.size, args.frames)
    rows = ac.ceilings(replay, every, modes, args.train_s, lowpass, av1)
    print(f"{len(replay)} frames of {args.run}, textures {args.size}x{args.size}, face PSNR over the filled outline:")
    for what, db in rows:
        print(f"  {db:6.2f} dB  {what}")
    if args.json:
        try:
            with open(args.json, "w") as fh:
                json.dump({"run": str(args.run), "frames": len(replay), "size": args.size,
                           "rows": [{"what": w, "face_psnr_db": d} for w, d in rows]}, fh, indent=1)
        except OSError as e:
            raise InputError(f"cannot write {args.json}: {e.strerror}") from None
    return 0


if __name__ == "__main__":
    raise SystemExit(run(main, prog=PROG))
