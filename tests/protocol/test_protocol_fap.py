"""MPEG-4 FAPs: conversion, sign conventions, .fap write -> read identity, the `python -m protocol fap` CLI."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.candide import default_model
from common.cli import run
from common.param_file import ParamTrack, load_track
from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape
from protocol.__main__ import main as protocol_main
from protocol.fap import (FAP_NAMES, HEAD_PITCH, HEAD_ROLL, HEAD_YAW, FapConverter, FapFileError, FapSequence,
                          fap_to_params, parse_fap, track_to_fap)


def test_fap_names_match_the_model():
    assert len(FAP_NAMES) == 68 and FAP_NAMES[47:50] == ("head_pitch", "head_yaw", "head_roll")
    for u in default_model().animation_units:
        if u.fap_number is not None:
            assert FAP_NAMES[u.fap_number - 1].replace("stretch", "strecth") in (u.name, u.name.replace("stretch", "strecth")), u


def test_head_angles_follow_mpeg4_directions():
    conv = FapConverter(PAPER_AUS)
    shape = FaceShape(au_names=PAPER_AUS)
    nose = 6                                    # ffp 9.15, front of the face
    top = int(np.argmax(default_model().vertices[:, 1]))
    base = shape.transform(np.zeros(12))
    for k, fap, check in ((0, HEAD_PITCH, lambda s: s[nose, 1] < base[nose, 1]),   # pitch > 0: nose down
                          (1, HEAD_YAW, lambda s: s[nose, 0] > base[nose, 0]),     # yaw > 0: to the face's left (+x)
                          (2, HEAD_ROLL, lambda s: s[top, 0] < base[top, 0])):     # roll > 0: top to the face's right
        p = np.zeros(12)
        p[k] = 0.1
        assert check(shape.transform(p))
        f = conv.to_faps(p)[0]
        assert f[fap - 1] == 10000 and np.count_nonzero(f) == 1


def test_au_columns_reproduce_the_displacements():
    m = default_model()
    conv = FapConverter(m.au_names[:11])
    by_name = dict(zip(conv.au_names, conv.residual))
    assert by_name["lip_presser"] < 0.02 and by_name["jaw_drop"] < 0.2 and by_name["eyes_closed"] < 0.2
    # jaw drop opens the jaw (FAP 3, positive = down) and lowers the chin (FAP 18)
    jaw = conv.matrix[:, conv.au_names.index("jaw_drop")]
    assert jaw[3 - 1] > 0 and jaw[18 - 1] > 0
    # the FAP form of a unit AU moves the FAP vertices like the AU itself, up to the stated residual
    basis = np.stack([m.fapu[u.fapu] * u.displacement for u in m.animation_units if u.fap_number and u.fapu], -1)
    numbers = [u.fap_number for u in m.animation_units if u.fap_number and u.fapu]
    disp = basis @ jaw[np.array(numbers) - 1]
    assert np.linalg.norm(disp - m.au("jaw_drop").displacement) <= 0.2 * np.linalg.norm(m.au("jaw_drop").displacement)


def test_params_to_faps_and_back():
    rng = np.random.default_rng(0)
    p = np.zeros((40, 12))
    p[:, :3] = rng.uniform(-0.3, 0.3, (40, 3))
    p[:, 6:] = rng.uniform(-0.5, 1.0, (40, 6))
    seq = track_to_fap(p, PAPER_AUS, 25.0)
    back = fap_to_params(parse_fap(seq.to_text()), PAPER_AUS)
    assert np.abs(back[:, :3] - p[:, :3]).max() <= 0.5e-5 + 1e-12       # integer AU of 1e-5 rad
    assert np.all(back[:, 3:6] == 0)                                     # scale, tx, ty are not FAPs
    assert np.abs(back[:, 6:] - p[:, 6:]).max() < 0.02                   # integer FAPU rounding


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(0, 6), st.sampled_from([25.0, 12.5, 30.0, 29.97]))
def test_fap_file_write_read_identity(seed, n, fps):
    rng = np.random.default_rng(seed)
    masks = rng.random((n, 68)) < rng.uniform(0, 1)
    values = rng.integers(-10 ** 6, 10 ** 6, (n, 68))
    vis = np.where(masks[:, :1], rng.integers(0, 100, (n, 4)), 0)
    exp = np.where(masks[:, 1:2], rng.integers(0, 100, (n, 6)), 0)
    seq = FapSequence("test_seq", fps, masks, values, visemes=vis, expressions=exp)
    text = seq.to_text()
    assert text.splitlines()[0] == f"2.1 test_seq {fps:g} {n}"
    back = parse_fap(text)
    assert back == seq and back.to_text() == text


def test_fap_reader_skips_comments_and_rejects_malformed():
    mask = " ".join(["0"] * 47 + ["1"] + ["0"] * 20)
    text = f"# made by hand\n2.1 hand 25 2\n{mask}\n0 123\n\n# comment\n{mask}\n1 -5\n"
    seq = parse_fap(text)
    assert list(seq.values[:, HEAD_PITCH - 1]) == [123, -5] and seq.name == "hand"
    for bad, why in ((text.replace("2.1", "3.0", 1), "version"), (text.replace("0 123", "0 123 7"), "needs 2"),
                     (text.replace("0 123", "0 1.5"), "integers"), (text.replace("25 2", "25 3"), "announces 3"),
                     (text.replace("1 -5", "0 -5"), "frame number 0 after 0"), ("", "empty"),
                     (text.replace(mask, mask[:-2], 1), "68 values")):
        with pytest.raises(FapFileError, match=why):
            parse_fap(bad)


def test_cli_round_trip(tmp_path, capsys):
    rng = np.random.default_rng(1)
    params = np.zeros((30, 12))
    params[:, :3] = rng.uniform(-0.2, 0.2, (30, 3))
    params[:, 3:6] = rng.uniform(-0.1, 0.1, (30, 3))
    params[:, 6:] = rng.uniform(0.0, 0.8, (30, 6))
    shape = FaceShape(au_names=PAPER_AUS)
    track = ParamTrack(list(GLOBAL_NAMES + PAPER_AUS), params, [], np.zeros(0),
                       np.stack([shape.project(p, 512, 512) for p in params]), (512, 512), 25.0)
    track.save(tmp_path / "p.npz")
    assert run(protocol_main, ["fap", str(tmp_path / "p.npz"), "--out", str(tmp_path / "p.fap")]) == 0
    text = (tmp_path / "p.fap").read_text()
    assert text.startswith("2.1 p 25 30\n") and len(text.splitlines()) == 61
    assert run(protocol_main, ["fap", str(tmp_path / "p.fap"), "--out", str(tmp_path / "q.npz"),
                               "--size", "640", "480"]) == 0
    back = load_track(tmp_path / "q.npz")
    assert back.names == list(GLOBAL_NAMES + PAPER_AUS) and back.image_size == (640, 480) and back.fps == 25.0
    assert np.abs(back.params[:, :3] - track.params[:, :3]).max() < 1e-5
    assert np.abs(back.params[:, 6:] - track.params[:, 6:]).max() < 0.02
    capsys.readouterr()
    for argv in (["fap", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "x.fap")],
                 ["fap", str(tmp_path / "p.npz"), "--out", str(tmp_path / "x.txt")],
                 ["fap", str(tmp_path / "p.npz"), "--out", str(tmp_path / "x.npz")],
                 ["fap", str(tmp_path / "p.npz"), "--out", str(tmp_path / "no" / "x.fap")]):
        assert run(protocol_main, argv, prog="python -m protocol") == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error:" in err and "Traceback" not in err
    (tmp_path / "bad.fap").write_text("2.1 x 25 1\n0 0\n")
    assert run(protocol_main, ["fap", str(tmp_path / "bad.fap"), "--out", str(tmp_path / "y.npz")]) == 2
    with pytest.raises(SystemExit) as e:
        protocol_main(["nope"])
    assert e.value.code == 2
