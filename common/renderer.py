"""The one off-screen renderer of the textured Candide model (moderngl over EGL): synthesis (Sec. VIII),
the encoder's analysis-by-synthesis and the decoder all draw faces with it (paper Sec. II / Fig. 1).

Texture coordinates are `common.warp.texture_coords`, so rendering texture T at p and normalising the
render at the same projected vertices (Eq. 7) gives T back. Pixel convention as in `common.warp`: vertex
(u, v) in pixels, pixel (c, r) centred at (c + 0.5, r + 0.5), row 0 = top of the returned image.
"""
from __future__ import annotations

import threading

import numpy as np

from common.candide import Candide, default_model
from common.projection import FaceShape
from common.warp import texture_coords

EGL_PACKAGES = ("libegl1", "libgl1", "libegl-mesa0", "libgl1-mesa-dri")
DEPTH_SCALE = 1.0 / 64.0   # model-unit depth -> clip z; faces within +-64 units of the image plane are drawn


class RendererError(RuntimeError):
    """No OpenGL 3.3 context could be made through EGL (missing system libraries or no driver)."""


def egl_error_message(reason: object = "") -> str:
    """The one-line message of a failed context creation, naming the packages that provide EGL."""
    detail = " ".join(str(reason).split())
    return ("cannot create an off-screen OpenGL context through EGL"
            + (f" ({detail})" if detail else "")
            + f"; install the EGL/Mesa packages: sudo apt-get install {' '.join(EGL_PACKAGES)}")


_LOCAL = threading.local()   # the context of each rendering thread (an EGL context is current in one thread)

_FACE_VS = """
#version 330
uniform vec2 size;
uniform float depth_scale;
in vec2 in_pos;      // pixels, v down
in float in_depth;   // model units towards the camera
in vec2 in_uv;
out vec2 v_uv;
void main() {
    // v down maps to window y up from the bottom row, so the read-back's first row is the image's top row
    gl_Position = vec4(2.0 * in_pos.x / size.x - 1.0, 2.0 * in_pos.y / size.y - 1.0,
                       -in_depth * depth_scale, 1.0);
    v_uv = in_uv;
}
"""
_FACE_FS = """
#version 330
uniform sampler2D face_texture;
in vec2 v_uv;
layout(location = 0) out vec4 colour;
layout(location = 1) out float cover;
void main() {
    colour = vec4(texture(face_texture, v_uv).rgb, 1.0);
    cover = 1.0;
}
"""
_BACKGROUND_VS = """
#version 330
in vec2 in_corner;
void main() { gl_Position = vec4(in_corner, 0.0, 1.0); }
"""
_BACKGROUND_FS = """
#version 330
uniform sampler2D background;
layout(location = 0) out vec4 colour;
layout(location = 1) out float cover;
void main() {
    colour = vec4(texelFetch(background, ivec2(gl_FragCoord.xy), 0).rgb, 1.0);
    cover = 0.0;
}
"""


def context():
    """The standalone moderngl context (EGL) of the calling thread, created on its first use and then
    reused by every Renderer of that thread: in the usual single rendering thread, one per process."""
    ctx = getattr(_LOCAL, "context", None)
    if ctx is None:
        try:
            import moderngl
            ctx = moderngl.create_standalone_context(backend="egl", require=330)
        except Exception as exc:  # ImportError, moderngl.Error, OSError from a missing libEGL...
            raise RendererError(egl_error_message(exc)) from exc
        ctx.extra = {}              # compiled programs, shared by this context's Renderers
        _LOCAL.context = ctx
    return ctx


def _program(name: str):
    ctx = context()
    if name not in ctx.extra:
        vs, fs = {"face": (_FACE_VS, _FACE_FS), "background": (_BACKGROUND_VS, _BACKGROUND_FS)}[name]
        ctx.extra[name] = ctx.program(vertex_shader=vs, fragment_shader=fs)
    return ctx.extra[name]


class Renderer:
    """Draws the textured Candide triangles with a depth test into a W x H off-screen framebuffer.

    Buffers, vertex arrays and the framebuffer are made once; per frame only the 113 vertex positions and
    depths are uploaded and the frame is read back into a fresh array. Deterministic: same inputs, same bytes.
    A Renderer belongs to the thread that made it (its GL context is current there only).
    """

    def __init__(self, width: int, height: int, model: Candide | None = None):
        import moderngl
        self.width, self.height = int(width), int(height)
        if self.width < 1 or self.height < 1:
            raise ValueError(f"render size must be positive, got {width}x{height}")
        self.model = model or default_model()
        self.ctx = ctx = context()
        self._thread = threading.get_ident()
        n = len(self.model.vertices)
        self._n_vertices = n
        self._positions = np.zeros((n, 3), np.float32)          # u, v, depth per vertex
        self._vbo = ctx.buffer(reserve=self._positions.nbytes, dynamic=True)
        self._uvbo = ctx.buffer(texture_coords(self.model).astype(np.float32).tobytes())
        self._ibo = ctx.buffer(np.ascontiguousarray(self.model.triangles, np.int32).tobytes())
        self._face_program = _program("face")
        self._vao = ctx.vertex_array(self._face_program,
                                     [(self._vbo, "2f 1f", "in_pos", "in_depth"), (self._uvbo, "2f", "in_uv")],
                                     index_buffer=self._ibo, index_element_size=4)
        self._colour_rb = ctx.renderbuffer((self.width, self.height), 4)
        self._cover_rb = ctx.renderbuffer((self.width, self.height), 1)
        self._depth_rb = ctx.depth_renderbuffer((self.width, self.height))
        self.fbo = ctx.framebuffer(color_attachments=[self._colour_rb, self._cover_rb],
                                   depth_attachment=self._depth_rb)
        self._cover = np.empty((self.height, self.width), np.uint8)
        self._texture = None
        self._texture_size = None
        self._background_tex = None
        self._background_vao = None
        self._linear = moderngl.LINEAR
        self._released = False
        self.set_texture(np.full((1, 1, 3), 128, np.uint8))     # mid grey until a face texture is set

    def _check(self) -> None:
        if self._released:
            raise RendererError("this Renderer has been released")
        if threading.get_ident() != self._thread:
            raise RendererError("a Renderer renders only in the thread that created it (its OpenGL context "
                                "is current there); create one Renderer per rendering thread")

    # ---- inputs ------------------------------------------------------------------------------------
    def set_texture(self, texture: np.ndarray) -> None:
        """The face texture: RGB uint8 (h, w, 3) in standard texture space (row 0 = v 0 = top), any size."""
        self._check()
        texture = np.ascontiguousarray(texture, dtype=np.uint8)
        if texture.ndim == 2:
            texture = np.ascontiguousarray(np.repeat(texture[:, :, None], 3, axis=2))
        if texture.ndim != 3 or texture.shape[2] != 3:
            raise ValueError(f"texture must be RGB (h, w, 3), got {texture.shape}")
        size = (texture.shape[1], texture.shape[0])
        if self._texture is None or self._texture_size != size:
            if self._texture is not None:
                self._texture.release()
            self._texture = self.ctx.texture(size, 3, texture, alignment=1)
            self._texture.filter = (self._linear, self._linear)
            self._texture.repeat_x = self._texture.repeat_y = False
            self._texture_size = size
        else:
            self._texture.write(texture, alignment=1)

    def _set_background(self, background: np.ndarray) -> None:
        bg = np.ascontiguousarray(background, dtype=np.uint8)
        if bg.shape != (self.height, self.width, 3):
            raise ValueError(f"background must be ({self.height}, {self.width}, 3) RGB, got {bg.shape}")
        if self._background_tex is None:
            self._background_tex = self.ctx.texture((self.width, self.height), 3, alignment=1)
            program = _program("background")
            program["background"].value = 1
            corners = np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32)
            self._background_vbo = self.ctx.buffer(corners.tobytes())
            self._background_vao = self.ctx.vertex_array(program, [(self._background_vbo, "2f", "in_corner")])
        self._background_tex.write(bg, alignment=1)

    # ---- drawing -----------------------------------------------------------------------------------
    def render(self, vertices, depth, background: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Draw the face at projected `vertices` (113, 2) pixels with `depth` (113,) model-unit z towards the
        camera (larger = nearer; `FaceShape.project_with_depth`). `background`: None = black, or an RGB
        uint8 (H, W, 3) image behind the face. Returns (frame RGB uint8 (H, W, 3), face mask (H, W) bool)."""
        import moderngl
        self._check()
        vertices = np.asarray(vertices, np.float64)
        depth = np.asarray(depth, np.float64)
        if vertices.shape != (self._n_vertices, 2) or depth.shape != (self._n_vertices,):
            raise ValueError(f"vertices must be ({self._n_vertices}, 2) and depth ({self._n_vertices},), "
                             f"got {vertices.shape} and {depth.shape}")
        self._positions[:, :2] = vertices
        self._positions[:, 2] = depth
        self._vbo.write(self._positions)
        ctx = self.ctx
        self.fbo.use()
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        if background is not None:
            self._set_background(background)
            ctx.disable(moderngl.DEPTH_TEST)
            self._background_tex.use(location=1)
            self._background_vao.render(moderngl.TRIANGLE_STRIP)
        ctx.enable(moderngl.DEPTH_TEST)
        program = self._face_program          # shared by every Renderer: set this one's uniforms each frame
        program["size"].value = (float(self.width), float(self.height))
        program["depth_scale"].value = DEPTH_SCALE
        program["face_texture"].value = 0
        self._texture.use(location=0)
        self._vao.render(moderngl.TRIANGLES)
        frame = np.empty((self.height, self.width, 3), np.uint8)
        self.fbo.read_into(frame, components=3, attachment=0, alignment=1)
        self.fbo.read_into(self._cover, components=1, attachment=1, alignment=1)
        return frame, self._cover > 0

    def render_params(self, shape: FaceShape, p) -> tuple[np.ndarray, np.ndarray]:
        """Convenience: render the person's model `shape` at parameters p (vector or FaceParams) on black."""
        vertices, depth = shape.project_with_depth(p, self.width, self.height)
        return self.render(vertices, depth)

    # ---- lifetime ----------------------------------------------------------------------------------
    def release(self) -> None:
        """Free this renderer's GL objects (the shared context and programs stay)."""
        if self._released:
            return
        self._released = True
        for obj in (self._vao, self._vbo, self._uvbo, self._ibo, self.fbo, self._colour_rb, self._cover_rb,
                    self._depth_rb, self._texture, self._background_tex, self._background_vao,
                    getattr(self, "_background_vbo", None)):
            if obj is not None:
                obj.release()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __repr__(self) -> str:
        return f"Renderer({self.width}x{self.height}, texture={self._texture_size})"
