"""The one off-screen renderer of the textured Candide model (moderngl over EGL): synthesis (Sec. VIII),
the encoder's analysis-by-synthesis and the decoder all draw faces with it (paper Sec. II / Fig. 1), in front of
the scene around the face when one is set (common.scene, Sec. VI.C), with a feathered edge.

Texture coordinates, triangles and depth layers are those of the texture's convention
(`common.texture_space`, the same the Normaliser uses), so rendering texture T at p and normalising the render
at the same projected vertices (Eq. 7) gives T back. Pixel convention as in `common.warp`: vertex (u, v) in
pixels, pixel (c, r) centred at (c + 0.5, r + 0.5), row 0 = top of the returned image.
"""
from __future__ import annotations

import math
import os
import threading

import cv2
import numpy as np

from common.candide import Candide, default_model
from common.projection import FaceShape, vertex_bounds
from common.scene import FEATHER_SIZE, feather_map
from common.texture_space import CURRENT_CONVENTION, texture_space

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
uniform float depth_offset;   // model units this draw's triangles lie behind the surface (the interior layer)
in vec2 in_pos;      // pixels, v down
in float in_depth;   // model units towards the camera
in vec2 in_uv;
out vec2 v_uv;
void main() {
    // v down maps to window y up from the bottom row, so the read-back's first row is the image's top row
    gl_Position = vec4(2.0 * in_pos.x / size.x - 1.0, 2.0 * in_pos.y / size.y - 1.0,
                       (depth_offset - in_depth) * depth_scale, 1.0);
    v_uv = in_uv;
}
"""
_FACE_FS = """
#version 330
uniform sampler2D face_texture;
uniform sampler2D feather;
uniform bool feathered;
in vec2 v_uv;
out vec4 colour;
void main() {
    // alpha > 0 = face: the mask is the alpha channel. In front of a scene the face's edge fades into it
    // (blending by alpha); the least alpha, 1/255, keeps the edge in the mask
    float a = feathered ? max(texture(feather, v_uv).r, 1.0 / 255.0) : 1.0;
    colour = vec4(texture(face_texture, v_uv).rgb, a);
}
"""
_SCENE_VS = """
#version 330
uniform vec2 size;
in vec2 in_pos;      // pixels, v down
in vec2 in_uv;
out vec2 v_uv;
void main() {
    gl_Position = vec4(2.0 * in_pos.x / size.x - 1.0, 2.0 * in_pos.y / size.y - 1.0, 0.0, 1.0);
    v_uv = in_uv;
}
"""
_SCENE_FS = """
#version 330
uniform sampler2D scene;
in vec2 v_uv;
out vec4 colour;
void main() {
    colour = vec4(texture(scene, v_uv).rgb, 0.0);     // alpha 0: not face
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
out vec4 colour;
void main() {
    colour = vec4(texelFetch(background, ivec2(gl_FragCoord.xy), 0).rgb, 0.0);   // alpha 0: not face
}
"""


def context():
    """The standalone moderngl context (EGL) of the calling thread, created on its first use and then
    reused by every Renderer of that thread: in the usual single rendering thread, one per process."""
    ctx = getattr(_LOCAL, "context", None)
    if ctx is None:
        # Mesa llvmpipe (the CPU driver of a machine without a GPU) rasterises in the calling thread: a face
        # is a few hundred triangles, and waking its worker threads every frame costs more than they save
        # (about 0.3 ms a frame here); set LP_NUM_THREADS yourself to override. GPU drivers ignore it.
        os.environ.setdefault("LP_NUM_THREADS", "0")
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
        vs, fs = {"face": (_FACE_VS, _FACE_FS), "background": (_BACKGROUND_VS, _BACKGROUND_FS),
                  "scene": (_SCENE_VS, _SCENE_FS)}[name]
        ctx.extra[name] = ctx.program(vertex_shader=vs, fragment_shader=fs)
    return ctx.extra[name]


def grown_box(r0: int, c0: int, r1: int, c1: int, shape, margin: int = 0,
              align: int = 1) -> tuple[slice, slice] | None:
    """Rows r0..r1 and columns c0..c1 (inclusive) grown by `margin` pixels and clipped to an image of
    `shape` (H, W), the top-left corner moved back onto a multiple of `align`, as (rows, cols) slices;
    None when nothing of it is inside the image."""
    h, w = shape[:2]
    r0, c0 = max(0, r0 - margin), max(0, c0 - margin)
    r0, c0 = r0 - r0 % align, c0 - c0 % align
    r1, c1 = min(h, r1 + 1 + margin), min(w, c1 + 1 + margin)
    if r1 <= r0 or c1 <= c0:
        return None
    return slice(r0, r1), slice(c0, c1)


def _split(rgba: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A read-back RGBA image -> (RGB uint8 frame, face mask = alpha > 0), both new arrays."""
    return cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB), cv2.extractChannel(rgba, 3) > 0


class Renderer:
    """Draws the textured Candide triangles with a depth test into a W x H off-screen framebuffer.

    Buffers, vertex arrays and the framebuffer are made once (per texture convention); per frame only the 113
    vertex positions and depths are uploaded and the frame is read back into a fresh array. The texture's
    convention (`set_texture`) says which triangles are drawn with which texture coordinates: in the current
    one the skin first, then the interior layer (eyeballs, mouth) pushed INTERIOR_DEPTH back. Deterministic:
    same inputs, same bytes. A Renderer belongs to the thread that made it (its GL context is current there).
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
        self._drawn = self.model.used_vertices()                 # the vertices some triangle uses
        self._positions = np.zeros((n, 3), np.float32)          # u, v, depth per vertex
        self._vbo = ctx.buffer(reserve=self._positions.nbytes, dynamic=True)
        self._face_program = _program("face")
        self._meshes = {}                # convention -> (texture space, uv buffer, index buffer, vertex array, feather)
        self._mesh = None
        self._colour_rb = ctx.renderbuffer((self.width, self.height), 4)    # RGB + alpha = face coverage
        self._depth_rb = ctx.depth_renderbuffer((self.width, self.height))
        self.fbo = ctx.framebuffer(color_attachments=[self._colour_rb], depth_attachment=self._depth_rb)
        self._rgba = np.empty((self.height, self.width, 4), np.uint8)
        self._texture = None
        self._texture_size = None
        self._background_tex = None
        self._background_vao = None
        self._scene = None                   # (mesh, texture, position buffer, uv buffer, index buffer, vao) or None
        self.scene_motion = None             # the frame's scene motion (2, 2) pixels (SceneMesh.vertices); None: none
        self._gl = moderngl                  # the module, for its constants in the per-frame calls
        self._linear = moderngl.LINEAR
        self._released = False
        self.set_texture(np.full((1, 1, 3), 128, np.uint8))     # mid grey until a face texture is set

    def _use_convention(self, convention) -> None:
        """Draw with the texture space of `convention` from now on (its buffers made on first use)."""
        space = texture_space(self.model, convention)
        if space.convention not in self._meshes:
            uvbo = self.ctx.buffer(np.ascontiguousarray(space.uv, np.float32).tobytes())
            ibo = self.ctx.buffer(np.ascontiguousarray(space.triangles, np.int32).tobytes())
            vao = self.ctx.vertex_array(self._face_program,
                                        [(self._vbo, "2f 1f", "in_pos", "in_depth"), (uvbo, "2f", "in_uv")],
                                        index_buffer=ibo, index_element_size=4)
            # the face's opacity in front of a scene, in this texture space
            feather = self.ctx.texture((FEATHER_SIZE, FEATHER_SIZE), 1,
                                       feather_map(space.uv, space.triangles[:space.n_front]).tobytes(), dtype="f4")
            feather.filter = (self._gl.LINEAR, self._gl.LINEAR)
            feather.repeat_x = feather.repeat_y = False
            self._meshes[space.convention] = (space, uvbo, ibo, vao, feather)
        self._mesh = self._meshes[space.convention]

    def _check(self) -> None:
        if self._released:
            raise RendererError("this Renderer has been released")
        if threading.get_ident() != self._thread:
            raise RendererError("a Renderer renders only in the thread that created it (its OpenGL context "
                                "is current there); create one Renderer per rendering thread")

    # ---- inputs ------------------------------------------------------------------------------------
    def set_texture(self, texture: np.ndarray, convention=CURRENT_CONVENTION) -> None:
        """The face texture: RGB uint8 (h, w, 3) in standard texture space (row 0 = v 0 = top), any size, laid
        out in texture-coordinate `convention` (common.texture_space; the texture message's convention)."""
        self._check()
        self._use_convention(convention)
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

    def set_scene(self, image: np.ndarray | None, mesh=None) -> None:
        """The scene around the face (common.scene.SceneMesh `mesh`, textured with RGB uint8 `image`, any size),
        drawn behind the face in every render from now on, the face's edge fading into it; None: black again."""
        self._check()
        self._release_scene()
        if image is None:
            return
        image = np.ascontiguousarray(image, dtype=np.uint8)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"scene must be RGB (h, w, 3), got {image.shape}")
        if tuple(mesh.frame_size) != (self.width, self.height):
            raise ValueError(f"scene mesh for {mesh.frame_size}, renderer is {self.width}x{self.height}")
        tex = self.ctx.texture((image.shape[1], image.shape[0]), 3, image, alignment=1)
        tex.filter = (self._linear, self._linear)
        tex.repeat_x = tex.repeat_y = False
        pos = self.ctx.buffer(reserve=mesh.n_vertices * 8, dynamic=True)
        uv = self.ctx.buffer(np.ascontiguousarray(mesh.texcoords, np.float32).tobytes())
        ibo = self.ctx.buffer(np.ascontiguousarray(mesh.triangles, np.int32).tobytes())
        vao = self.ctx.vertex_array(_program("scene"), [(pos, "2f", "in_pos"), (uv, "2f", "in_uv")],
                                    index_buffer=ibo, index_element_size=4)
        self._scene = (mesh, tex, pos, uv, ibo, vao)

    @property
    def has_scene(self) -> bool:
        return self._scene is not None

    def _release_scene(self) -> None:
        if self._scene is not None:
            for obj in self._scene[1:]:
                obj.release()
            self._scene = None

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
    def _upload(self, vertices, depth) -> None:
        vertices = np.asarray(vertices, np.float64)
        depth = np.asarray(depth, np.float64)
        if vertices.shape != (self._n_vertices, 2) or depth.shape != (self._n_vertices,):
            raise ValueError(f"vertices must be ({self._n_vertices}, 2) and depth ({self._n_vertices},), "
                             f"got {vertices.shape} and {depth.shape}")
        self._positions[:, :2] = vertices
        self._positions[:, 2] = depth
        self._vbo.write(self._positions)

    def _draw_scene(self, vertices) -> None:
        """The scene's mesh placed by the face at `vertices` (113, 2), behind everything (no depth test)."""
        mesh, tex, pos, _, _, vao = self._scene
        pos.write(np.ascontiguousarray(mesh.vertices(vertices, self.scene_motion), np.float32))
        self.ctx.disable(self._gl.DEPTH_TEST)
        program = _program("scene")
        program["size"].value = (float(self.width), float(self.height))
        program["scene"].value = 3
        tex.use(location=3)
        vao.render(self._gl.TRIANGLES)

    def _draw_face(self) -> None:
        gl = self._gl
        self.ctx.enable(gl.DEPTH_TEST)
        program = self._face_program          # shared by every Renderer: set this one's uniforms each frame
        program["size"].value = (float(self.width), float(self.height))
        program["depth_scale"].value = DEPTH_SCALE
        program["face_texture"].value = 0
        program["feather"].value = 2
        program["feathered"].value = self._scene is not None
        self._texture.use(location=0)
        space, _, _, vao, feather = self._mesh
        feather.use(location=2)
        if self._scene is not None:           # colour: face over scene by alpha; alpha: the face's coverage
            self.ctx.enable(gl.BLEND)
            self.ctx.blend_func = gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA, gl.ONE, gl.ONE_MINUS_SRC_ALPHA
        front, total = 3 * space.n_front, 3 * len(space.triangles)
        program["depth_offset"].value = 0.0
        vao.render(gl.TRIANGLES, vertices=front)                     # the skin
        if total > front:                                            # the interior layer, behind it
            program["depth_offset"].value = space.interior_depth
            vao.render(gl.TRIANGLES, vertices=total - front, first=front)
        self.ctx.disable(gl.BLEND)

    def render(self, vertices, depth, background: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Draw the face at projected `vertices` (113, 2) pixels with `depth` (113,) model-unit z towards the
        camera (larger = nearer; `FaceShape.project_with_depth`). `background`: None = black, or an RGB
        uint8 (H, W, 3) image behind the face. Returns (frame RGB uint8 (H, W, 3), face mask (H, W) bool)."""
        self._check()
        self._upload(vertices, depth)
        self.fbo.use()
        self.fbo.scissor = None
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        if background is not None:
            self._set_background(background)
            self.ctx.disable(self._gl.DEPTH_TEST)
            self._background_tex.use(location=1)
            self._background_vao.render(self._gl.TRIANGLE_STRIP)
        if self._scene is not None:
            self._draw_scene(vertices)
        self._draw_face()
        self.fbo.read_into(self._rgba, components=4, alignment=1)
        return _split(self._rgba)

    def face_box(self, vertices, margin: int = 0, align: int = 1) -> tuple[slice, slice] | None:
        """The image rows and columns (slices) the face at `vertices` can cover - the bounding box of the
        triangles' vertices grown by `margin` pixels, clipped to the frame, its top-left corner moved back
        onto a multiple of `align`; None when it misses the frame."""
        u0, v0, u1, v1, _ = vertex_bounds(vertices, self._drawn)
        if not all(map(math.isfinite, (u0, v0, u1, v1))):
            return None
        return grown_box(math.floor(v0), math.floor(u0), math.ceil(v1), math.ceil(u1), (self.height, self.width),
                         margin, align)

    def render_region(self, vertices, depth, margin: int = 0, align: int = 1):
        """`render` (on black or the scene), restricted to `face_box(vertices, margin, align)`: only that box is
        cleared, drawn and read back, and its pixels are those of the full render (the scissor clips fragments, it
        does not move them). Returns (frame crop RGB uint8, mask crop bool, (rows, cols) slices), or None when
        the box misses the frame. A 512x512 read-back costs more than the drawing, and the face covers a
        fraction of the frame."""
        region = self.render_region_rgba(vertices, depth, margin, align)
        return None if region is None else (*_split(region[0]), region[1])

    def render_region_rgba(self, vertices, depth, margin: int = 0, align: int = 1):
        """`render_region` without splitting the read-back: (RGBA uint8 crop, alpha > 0 = face; (rows, cols)
        slices), or None. The crop is this Renderer's read-back buffer, valid until its next render: the
        analysis-by-synthesis path, which measures it at once."""
        self._check()
        box = self.face_box(vertices, margin, align)
        if box is None:
            return None
        self._upload(vertices, depth)
        rows, cols = box
        # window y runs up from the bottom row, and image row r is window row r (see the vertex shader)
        viewport = (cols.start, rows.start, cols.stop - cols.start, rows.stop - rows.start)
        # Only the box is cleared, drawn and read: the rest of the frame's tiles are not touched at all, which
        # matters more than llvmpipe's fast whole-frame clear once the caches are cold (a 512 x 512 frame's
        # tiles cost about 0.6 ms to refill)
        self.fbo.use()
        self.fbo.scissor = viewport
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=viewport)
        if self._scene is not None:
            self._draw_scene(vertices)
        self._draw_face()
        self.fbo.scissor = None
        h, w = viewport[3], viewport[2]
        rgba = self._rgba.reshape(-1)[:h * w * 4].reshape(h, w, 4)   # the front of the read-back buffer
        self.fbo.read_into(rgba, viewport=viewport, components=4, alignment=1)
        return rgba, box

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
        self._release_scene()
        meshes = [obj for _, *buffers in self._meshes.values() for obj in reversed(buffers)]
        for obj in (*meshes, self._vbo, self.fbo, self._colour_rb, self._depth_rb,
                    self._texture, self._background_tex, self._background_vao,
                    getattr(self, "_background_vbo", None)):
            if obj is not None:
                obj.release()

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __repr__(self) -> str:
        return f"Renderer({self.width}x{self.height}, texture={self._texture_size})"
