"""dlib face detection and 68 landmarks (encoder/landmarks.py) with the Candide fit on real and rendered faces."""
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from skimage import data

from common.landmark_fit import candide_points, fit_landmarks, normalised_mean_error
from common.params import FaceParams
from encoder.landmarks import MODEL_FILE, LandmarkDetector, box_from_points, predictor_path

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FRANCK = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data", "franck.mp4")


@pytest.fixture(scope="module")
def detector():
    return LandmarkDetector()


@pytest.fixture(scope="module")
def astronaut():
    return data.astronaut()


def test_detects_the_astronaut_and_the_fit_residual_is_a_few_pixels(detector, astronaut):
    faces = detector.detect(astronaut)
    assert len(faces) == 1
    face = faces[0]
    left, top, right, bottom = face.box
    assert 150 < left < right < 300 and 50 < top < bottom < 220      # her face, upper middle of the photo
    assert face.points.shape == (68, 2) and face.score > 0
    fit = fit_landmarks(face.points, astronaut.shape[1], astronaut.shape[0])
    assert fit.residual_px < 3.0
    assert abs(fit.params.rz) < 0.15 and abs(fit.params.ry) < 0.15      # a near-frontal portrait
    v = fit.vertices(astronaut.shape[1], astronaut.shape[0])
    assert normalised_mean_error(candide_points(v), face.points) < 0.05


def test_no_face_in_a_blank_image(detector):
    assert detector.detect(np.full((240, 320, 3), 127, np.uint8)) == []
    assert detector.detect(np.zeros((100, 100), np.uint8)) == []      # grey input is accepted


def test_landmarks_for_a_given_box_match_detection(detector, astronaut):
    face = detector.detect(astronaut)[0]
    np.testing.assert_array_equal(detector.landmarks(astronaut, face.box), face.points)
    # tracking by detection: a box from the previous points gives nearly the same points
    again = detector.landmarks(astronaut, box_from_points(face.points))
    assert np.abs(again - face.points).mean() < 3.0


def test_small_faces_are_found_by_the_upsampling_fallback(detector, astronaut):
    small = cv2.resize(astronaut, None, fx=0.45, fy=0.45, interpolation=cv2.INTER_AREA)
    import dlib
    assert len(dlib.get_frontal_face_detector()(small, 0)) == 0         # too small at upsample 0
    faces = detector.detect(small)
    assert faces and faces[0].box[0] < 0.6 * small.shape[1]


def test_fit_on_dlib_points_of_a_rendered_face_recovers_its_pose(detector, astronaut):
    from common.renderer import Renderer
    from demo.synthetic import fit_face

    source = fit_face(astronaut, detector)
    shape = source.fit.face_shape()
    renderer = Renderer(512, 512)
    renderer.set_texture(source.texture)
    try:
        for pose in [(0.0, 0.25, 0.0, 0.0, 0.0, -0.1), (0.1, -0.2, 0.1, 0.1, 0.1, -0.1), (0.1, 0.2, -0.1, -0.2, 0, 0)]:
            p = FaceParams(np.r_[pose, 0.3, 0, 0, 0, 0, 0])
            frame, _ = renderer.render_params(shape, p.vector())
            faces = detector.detect(frame)
            assert faces, pose
            fit = fit_landmarks(faces[0].points, 512, 512, sigma=source.fit.sigma)
            got = fit.params.pose
            assert abs(got[2] - pose[2]) < 0.03 and abs(got[1] - pose[1]) < 0.06, (pose, got)
            assert abs(got[0] - pose[0]) < 0.08, (pose, got)       # dlib under-reads pitch on renders
            assert abs(got[3] - pose[3]) < 0.03 and np.abs(got[4:] - pose[4:]).max() * 128 < 3.0, (pose, got)
            assert fit.residual_px < 4.0
    finally:
        renderer.release()


def test_fit_on_a_frame_of_franck(detector):
    if not os.path.exists(FRANCK):
        pytest.skip(f"test video not found at {os.path.normpath(FRANCK)}")
    cap = cv2.VideoCapture(FRANCK)
    ok, frame = cap.read()
    cap.release()
    assert ok
    faces = detector.detect(frame[:, :, ::-1])
    assert faces
    fit = fit_landmarks(faces[0].points, frame.shape[1], frame.shape[0])
    assert fit.residual_px < 4.0


def test_the_model_is_found_without_importing_face_recognition_models():
    """face_recognition_models' __init__ imports pkg_resources (absent from Python 3.12+ venvs): a fresh
    interpreter loads the detector and predictor with neither module ever imported."""
    code = ("import sys; from encoder.landmarks import LandmarkDetector, predictor_path; LandmarkDetector(); "
            "print(predictor_path()); print(sorted({'face_recognition_models', 'pkg_resources'} & set(sys.modules)))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    path, imported = done.stdout.strip().splitlines()
    assert imported == "[]"
    assert os.path.basename(path) == MODEL_FILE and os.path.getsize(path) > 90e6 and path == predictor_path()


@pytest.mark.parametrize("model", ["absent", "corrupt"])
def test_a_missing_or_broken_model_is_one_clear_line(tmp_path, model):
    """A face_recognition_models package earlier on sys.path without the model file (or with a damaged one):
    the automatic initialisation of `encoder track` stops with one line naming the file, exit 2."""
    package = tmp_path / "shadow" / "face_recognition_models"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("raise ImportError('must never be imported')\n")
    if model == "corrupt":
        (package / "models").mkdir()
        (package / "models" / MODEL_FILE).write_bytes(b"not a shape predictor")
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "000.png"), cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR))
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "shadow")}
    done = subprocess.run([sys.executable, "-m", "encoder", "track", str(frames), "--out", str(tmp_path / "p.npz"),
                           "--quiet"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert MODEL_FILE in lines[0]
    assert ("is missing" in lines[0]) == (model == "absent") and ("cannot load" in lines[0]) == (model == "corrupt")
