"""`python -m protocol fap IN --out OUT`: parameter file (.npz) to MPEG-4 `.fap` file and back.

The MPEG-4 FAP export the paper asks the tracker's output to allow (Sec. IV, requirements 2-3).
"""
from __future__ import annotations

import os
import re
import sys

import numpy as np

from common.cli import ArgumentParser, InputError, run
from common.param_file import ParamFileError, ParamTrack, load_track
from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape
from protocol.fap import FapFileError, fap_to_params, read_fap, track_to_fap

PROG = "python -m protocol fap"


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Convert a parameter file (.npz) to an MPEG-4 .fap file (FAPs in "
                       "FAPU units, head angles as FAPs 48-50) or a .fap file back to a parameter file.")
    p.add_argument("input", help="params.npz (from encoder track / demo synth) or file.fap")
    p.add_argument("--out", required=True, help="output: file.fap for an .npz input, params.npz for a .fap input")
    p.add_argument("--name", default=None, help="sequence name in the .fap header (default: the input's stem)")
    p.add_argument("--aus", default=",".join(PAPER_AUS),
                   help="AUs of the parameter file written from a .fap (comma-separated; default the paper's six)")
    p.add_argument("--size", type=int, nargs=2, default=(512, 512), metavar=("W", "H"),
                   help="image size of the parameter file written from a .fap (default 512 512)")
    return p


def _kind(path: str) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".npz", ".fap"):
        raise InputError(f"{path}: expected a .npz or .fap file")
    return ext


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    src, dst = _kind(args.input), _kind(args.out)
    if src == dst:
        raise InputError(f"--out must be a {'.fap' if src == '.npz' else '.npz'} file for a {src} input")
    if src == ".npz":
        try:
            track = load_track(args.input)
        except ParamFileError as e:
            raise InputError(str(e)) from None
        name = args.name or re.sub(r"\s+", "_", os.path.splitext(os.path.basename(args.input))[0]) or "mbvp"
        try:
            seq = track_to_fap(track.params, track.au_names, track.fps, name)
        except (KeyError, ValueError) as e:
            raise InputError(f"{args.input}: {e}") from None
        try:
            seq.write(args.out)
        except OSError as e:
            raise InputError(f"cannot write {args.out}: {e.strerror}") from None
        print(f"{args.out}: {len(seq)} frames, {int(seq.masks[0].sum()) if len(seq) else 0} FAPs at {seq.fps:g} fps")
        return 0
    try:
        seq = read_fap(args.input)
    except FapFileError as e:
        raise InputError(str(e)) from None
    aus = [a for a in args.aus.split(",") if a]
    w, h = args.size
    if w < 1 or h < 1:
        raise InputError("--size must be positive")
    try:
        params = fap_to_params(seq, aus)
        shape = FaceShape(au_names=aus)
    except KeyError as e:
        raise InputError(f"--aus: {e.args[0]}") from None
    vertices = np.stack([shape.project(p, w, h) for p in params]) if len(params) else np.zeros((0, 113, 2))
    track = ParamTrack(list(GLOBAL_NAMES) + aus, params, [], np.zeros(0), vertices, (w, h), seq.fps)
    try:
        track.save(args.out)
    except ParamFileError as e:
        raise InputError(str(e)) from None
    print(f"{args.out}: {len(track)} frames, {len(track.names)} parameters at {seq.fps:g} fps")
    return 0


if __name__ == "__main__":
    sys.exit(run(main, prog=PROG))
