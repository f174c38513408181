"""The parameters sent aligned to the decoder's texture (encoder.texture_alignment): a Gauss-Newton refinement of
the tracker's answer against a face drawn with that texture finds the parameters it was drawn at."""
import numpy as np
import pytest

from common.params import PAPER_AUS
from common.projection import FaceShape
from common.renderer import Renderer
from encoder.texture_alignment import MAX_MOVE_PX, TextureAlignment
from tests.face_textures import astronaut_face

W, H = 320, 240


@pytest.fixture(scope="module")
def scene():
    """A face drawn with the astronaut's texture at known parameters (on black), and that texture."""
    shape = FaceShape(au_names=PAPER_AUS)
    truth = np.zeros(shape.n_params)
    truth[:6] = (0.05, -0.12, 0.04, 0.0, 0.03, -0.02)   # a face about half the frame high
    truth[6:8] = (0.15, 0.1)                        # jaw drop, lip stretcher
    texture = astronaut_face()
    with Renderer(W, H) as r:
        r.set_texture(texture)
        frame, _ = r.render_params(shape, truth)
    return shape, truth, texture, frame


def vertex_error(shape, p, truth) -> float:
    return float(np.abs(shape.project(p, W, H) - shape.project(truth, W, H)).mean())


@pytest.mark.parametrize("seed", [1, 2, 4])
def test_refinement_finds_the_parameters_the_face_was_drawn_at(scene, seed):
    """From the truth perturbed by about a tracker's error (a pixel or so at the vertices), the refinement
    lands within a fraction of it."""
    shape, truth, texture, frame = scene
    rng = np.random.default_rng(seed)
    start = truth + rng.normal(0, 1, shape.n_params) * np.r_[[0.015, 0.015, 0.01, 0.015, 0.01, 0.01],
                                                             [0.04] * len(PAPER_AUS)]
    before = vertex_error(shape, start, truth)
    assert before > 0.4
    refined = TextureAlignment(shape, (W, H), texture).refine(frame, start)
    assert vertex_error(shape, refined, truth) < 0.4 * before


def test_a_change_of_light_does_not_move_the_geometry(scene):
    """The luma gain and offset are fitted with the geometry: a darker, lifted frame aligns as well."""
    shape, truth, texture, frame = scene
    start = truth.copy()
    start[:6] += (0.015, -0.015, 0.01, 0.015, 0.008, -0.008)
    relit = np.clip(frame.astype(np.float64) * 0.7 + 30, 0, 255).round().astype(np.uint8)
    relit[frame.sum(2) == 0] = 0                    # the background stays black
    refined = TextureAlignment(shape, (W, H), texture).refine(relit, start)
    assert vertex_error(shape, refined, truth) < 0.4 * vertex_error(shape, start, truth)


def test_the_answer_is_the_trackers_where_alignment_cannot_be_believed(scene):
    shape, truth, texture, frame = scene
    alignment = TextureAlignment(shape, (W, H), texture)
    outside = truth.copy()
    outside[4] = 1.6                                # the face half out of the frame
    assert np.array_equal(alignment.refine(frame, outside), outside)
    assert np.array_equal(alignment.refine(frame.astype(np.float32), truth), truth)   # not an 8-bit frame
    nan = truth.copy()
    nan[0] = np.nan
    assert np.array_equal(alignment.refine(frame, nan), nan, equal_nan=True)
    # another face altogether (the texture mirrored and shifted): whatever it finds stays near the start
    other = np.ascontiguousarray(np.roll(texture[:, ::-1], 40, axis=0))
    refined = TextureAlignment(shape, (W, H), other).refine(frame, truth)
    assert np.abs(shape.project(refined, W, H) - shape.project(truth, W, H)).max() <= MAX_MOVE_PX + 1e-9


def test_a_new_texture_is_aligned_to(scene):
    """set_texture (a texture refresh) replaces what the parameters are aligned to."""
    shape, truth, texture, frame = scene
    start = truth.copy()
    start[:6] += (0.015, -0.015, 0.01, 0.015, 0.008, -0.008)
    alignment = TextureAlignment(shape, (W, H), np.full_like(texture, 128))   # a flat texture: nothing to align
    alignment.set_texture(texture)
    assert vertex_error(shape, alignment.refine(frame, start), truth) < 0.4 * vertex_error(shape, start, truth)
