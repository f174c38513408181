"""Benchmark of the foundation: geometric normalisation j(i, p) (Sec. VI.A, Eq. 7; the paper's brute-force
warp took 2 s), the one-time texture extraction and the off-screen renderer's frame rate with read-back.

`run(quick, progress)` returns medians of several timed runs after a warm-up (progress: demo.benchmarks.progress);
`markdown(result)` puts the targets beside.
"""
from __future__ import annotations

import time

import numpy as np

from common.projection import FaceShape
from common.warp import extract_texture, normaliser
from demo.benchmarks.progress import Steps
from demo.benchmarks.timing import median_ms

WARP_TARGET_MS = 0.1          # issue 2: <= 0.1 ms per 40 x 42 RGB normalisation
PAPER_BRUTE_FORCE_MS = 2000.0  # Sec. VII: "the image warping needs approximately 2 seconds"
RENDER_TARGET_FPS = 200.0      # issue 2: >= 200 frames/s at 512 x 512 including read-back
POSE = np.array([0.1, -0.2, 0.05, 0.0, 0.02, -0.03, 0.3, 0.1, 0.0, 0.2, 0.0, 0.1])
WARP_SIZES = (((40, 42), 2000), ((80, 84), 500), ((160, 168), 100))     # (normalised size, calls timed)
RENDER_SIDES = (256, 512, 1024)


def _frame(width=360, height=288):
    """A textured source frame the size of ../shared/data/franck.mp4 and the face's vertices in it."""
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    return image, FaceShape().project(POSE, width, height)


def run(quick: bool = False, progress=None) -> dict:
    steps = Steps(progress, 2 * len(WARP_SIZES) + 1 + len(RENDER_SIDES))
    runs = 3 if quick else 7
    image, vertices = _frame()
    result: dict = {"warp": {}, "render": {}, "runs": runs}
    for size, calls in WARP_SIZES:
        for colour in (True, False):
            warp = normaliser(size, colour)
            ms = median_ms(lambda: warp.vector(image, vertices), calls // (4 if quick else 1), runs)
            result["warp"][f"{size[0]}x{size[1]} {'rgb' if colour else 'grey'}"] = {
                "ms": ms, "pixels": warp.n_pixels, "vector_length": warp.vector_length}
            steps.step()
    t0 = time.perf_counter()
    normaliser((256, 256))
    result["texture_normaliser_build_ms"] = (time.perf_counter() - t0) * 1e3
    result["extract_texture_256_ms"] = median_ms(lambda: extract_texture(image, vertices, (256, 256)),
                                                  5 if quick else 20, runs)
    steps.step()
    try:
        from common.renderer import Renderer, RendererError
        import skimage.data
        import cv2
        texture = cv2.resize(skimage.data.astronaut()[30:230, 150:320], (256, 256), interpolation=cv2.INTER_AREA)
        shape = FaceShape()
        for side in RENDER_SIDES:
            with Renderer(side, side) as renderer:
                renderer.set_texture(texture)
                uv, depth = shape.project_with_depth(POSE, side, side)
                frames = {256: 400, 512: 200, 1024: 50}[side] // (5 if quick else 1)
                ms = median_ms(lambda: renderer.render(uv, depth), max(frames, 10), runs)
                entry = {"ms": ms, "fps": 1e3 / ms}
                if side == 512:
                    background = np.random.default_rng(1).integers(0, 256, (side, side, 3), dtype=np.uint8)
                    ms_bg = median_ms(lambda: renderer.render(uv, depth, background), max(frames // 2, 10), runs)
                    entry["fps_with_background"] = 1e3 / ms_bg
                    # what the decoder draws per frame in a session with a scene (issue 16): the scene's mesh
                    # warped with the face, the face feathered in front of it
                    from common.scene import SceneMesh
                    renderer.set_scene(background, SceneMesh((side, side), uv))
                    ms_scene = median_ms(lambda: renderer.render(uv, depth), max(frames // 2, 10), runs)
                    entry["fps_with_scene"] = 1e3 / ms_scene
                result["render"][f"{side}x{side}"] = entry
                steps.step()
    except RendererError as exc:          # no EGL: the warp figures still stand
        result["render_error"] = str(exc)
    return result


def markdown(result: dict) -> str:
    lines = ["### Foundation: geometric normalisation (Eq. 7) and renderer", "",
             "| measure | median | target |", "|---|---|---|"]
    for name, entry in result["warp"].items():
        target = (f"<= {WARP_TARGET_MS} ms (paper brute force {PAPER_BRUTE_FORCE_MS / 1e3:.0f} s)"
                  if name == "40x42 rgb" else "")
        lines.append(f"| Normaliser.vector {name} ({entry['vector_length']} values) | {entry['ms']:.3f} ms | {target} |")
    lines.append(f"| extract_texture 256x256 | {result['extract_texture_256_ms']:.2f} ms | one-time |")
    lines.append(f"| Normaliser build 256x256 (once per process) | {result['texture_normaliser_build_ms']:.1f} ms | |")
    for name, entry in result["render"].items():
        target = f">= {RENDER_TARGET_FPS:.0f} fps" if name == "512x512" else ""
        lines.append(f"| Renderer render + read-back {name} | {entry['fps']:.0f} fps ({entry['ms']:.2f} ms) | {target} |")
        if "fps_with_background" in entry:
            lines.append(f"| Renderer {name} over a background image | {entry['fps_with_background']:.0f} fps | |")
        if "fps_with_scene" in entry:
            lines.append(f"| Renderer {name} in front of a scene (its mesh warped with the face, feathered edge) | "
                         f"{entry['fps_with_scene']:.0f} fps | >= {RENDER_TARGET_FPS:.0f} fps |")
    if "render_error" in result:
        lines.append(f"| Renderer | unavailable: {result['render_error']} | |")
    lines.append("")
    lines.append(f"Medians of {result['runs']} runs after a warm-up; source frame 360x288 RGB.")
    return "\n".join(lines)


if __name__ == "__main__":
    import sys
    print(markdown(run(quick="--quick" in sys.argv[1:])))
