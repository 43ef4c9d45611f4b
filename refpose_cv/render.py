"""Off-screen rendering with moderngl on the EGL back-end (no display needed).

One :class:`Renderer` owns one GL context; it is reused for many renders and
closed explicitly (``close()`` or ``with Renderer() as r:``). The conversion from
an OpenCV camera (``K``, ``cam_from_obj``) to OpenGL clip space happens in
exactly one function, :func:`gl_clip_from_cv_cam`.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import threading
import weakref
from dataclasses import dataclass, field
from typing import Iterator, Optional, Sequence

import cv2
import numpy as np

from .closing import Closing
from .errors import ClosedError, InputError, RenderError
from .geometry import validate_K
from .mesh import Mesh

__all__ = ["Renderer", "RenderReuse", "RenderOutput", "SurfaceOutput", "Light", "gl_clip_from_cv_cam", "shader_digest",
           "renderer_or_own"]

_VERTEX_SHADER = """
#version 330
uniform mat4 clip_from_cam;
uniform mat4 cam_from_obj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_obj;
out vec3 v_cam;
out vec3 v_normal_cam;
out vec3 v_color;
out vec2 v_uv;
void main() {
    vec4 p_cam = cam_from_obj * vec4(in_pos, 1.0);
    v_obj = in_pos;
    v_cam = p_cam.xyz;
    v_normal_cam = mat3(cam_from_obj) * in_normal;
    v_color = in_color;
    v_uv = in_uv;
    gl_Position = clip_from_cam * p_cam;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform sampler2D tex;
uniform bool use_texture;
uniform vec3 light_dir_cam;   // direction the light travels, camera frame
uniform float ambient;
uniform float diffuse;
uniform float specular;
in vec3 v_obj;
in vec3 v_cam;
in vec3 v_normal_cam;
in vec3 v_color;
in vec2 v_uv;
layout(location = 0) out vec4 out_geom;
void main() {
    vec3 base = use_texture ? texture(tex, v_uv).rgb : v_color;
    vec3 n = normalize(v_normal_cam);
    vec3 view = normalize(-v_cam);
    if (dot(n, view) < 0.0) n = -n;   // two-sided lighting
    vec3 l = normalize(-light_dir_cam);
    float lambert = max(dot(n, l), 0.0);
    vec3 h = normalize(l + view);
    float spec = pow(max(dot(n, h), 0.0), 32.0);
    vec3 c = base * (ambient + diffuse * lambert) + specular * spec;
    // One float32 target holds everything: object coordinates and the colour packed as an
    // integer r + 256 g + 65536 b (< 2^24, exact in float32). One read-back per render.
    vec3 q = floor(clamp(c, 0.0, 1.0) * 255.0 + 0.5);
    out_geom = vec4(v_obj, q.r + 256.0 * q.g + 65536.0 * q.b);
}
"""


_SURFACE_FRAGMENT_SHADER = """
#version 330
uniform sampler2D tex;
uniform bool use_texture;
in vec3 v_obj;
in vec3 v_cam;
in vec3 v_normal_cam;
in vec3 v_color;
in vec2 v_uv;
layout(location = 0) out vec4 out_surface;
void main() {
    // What the shading shader lights: its (two-sided) normal and its base colour, packed as there.
    vec3 base = use_texture ? texture(tex, v_uv).rgb : v_color;
    vec3 n = normalize(v_normal_cam);
    if (dot(n, normalize(-v_cam)) < 0.0) n = -n;
    vec3 q = floor(clamp(base, 0.0, 1.0) * 255.0 + 0.5);
    out_surface = vec4(n, q.r + 256.0 * q.g + 65536.0 * q.b);
}
"""


def shader_digest() -> str:
    """Hex digest of the shaders: how a render looks besides its inputs (template cache keys include it)."""
    return hashlib.sha1((_VERTEX_SHADER + _FRAGMENT_SHADER).encode()).hexdigest()


@dataclass(frozen=True)
class Light:
    """A directional light plus ambient term.

    direction_cam : (3,) direction the light travels, camera frame (default: from the camera).
    ambient, diffuse, specular : intensities in [0, 1].
    """

    direction_cam: tuple = (0.0, 0.0, 1.0)
    ambient: float = 0.45
    diffuse: float = 0.6
    specular: float = 0.1


@dataclass
class SurfaceOutput:
    """What :meth:`Renderer.render_surface` produces, all at (H, W): what the shading shader lights.

    normals : float32 (H, W, 3), unit camera-frame normals as the shader interpolates them, turned to face the
        camera (two-sided); 0 outside the mask.
    albedo : uint8 (H, W, 3) BGR, the base colour (vertex colour or texture); black outside the mask.
    mask : bool (H, W).
    """

    normals: np.ndarray
    albedo: np.ndarray
    mask: np.ndarray


@dataclass
class RenderOutput:
    """What one render produces, all at (H, W).

    rgb : uint8 (H, W, 3) BGR (OpenCV order), black background.
    geometry : float32 (H, W, 3), object coordinates in mm (0 outside the mask).
    depth : float32 (H, W), z in the camera frame in mm (0 outside the mask); a property, computed from
        ``geometry`` and ``z_row`` on first use (the estimator never reads it) and kept.
    mask : bool (H, W).
    z_row : (4,) float32, the third row of the render's ``cam_from_obj`` (mm): z = z_row[:3] . G + z_row[3].
    """

    rgb: np.ndarray
    geometry: np.ndarray
    mask: np.ndarray
    z_row: np.ndarray
    _depth: Optional[np.ndarray] = field(default=None, repr=False, compare=False)

    @property
    def depth(self) -> np.ndarray:
        if self._depth is None:
            # Cheaper to recompute from G than to read back; read-only when G is (RenderReuse's shared renders).
            depth = self.geometry @ self.z_row[:3] + self.z_row[3]
            depth[~self.mask] = 0.0
            depth.flags.writeable = self.geometry.flags.writeable
            self._depth = depth
        return self._depth


def gl_clip_from_cv_cam(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """The one OpenCV -> OpenGL conversion: clip-space matrix for points in the OpenCV camera frame.

    Points stay in OpenCV's camera frame (x right, y down, z forward, mm). The matrix maps
    pixel ``(u, v)`` (centres at integers) to window coordinates ``(u + 0.5, v + 0.5)``, so that
    row ``v`` of the framebuffer read back by moderngl (bottom row first) is image row ``v``:
    no flip on read-back. Depth: ``z = near`` -> NDC -1, ``z = far`` -> +1.

    Returns a (4, 4) float64 matrix to be applied to column vectors.
    """
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = 2.0 * s / width
    P[0, 2] = 2.0 * (cx + 0.5) / width - 1.0
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 0.5) / height - 1.0
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


class _GpuMesh:
    """Buffers of one mesh on one context."""

    def __init__(self, ctx, prog, mesh: Mesh, surface_prog=None):
        v = mesh.vertices
        n = mesh.normals
        c = mesh.vertex_colors if mesh.vertex_colors is not None else np.full_like(v, 0.7)
        uv = mesh.uv if mesh.is_textured else np.zeros((len(v), 2), np.float32)
        data = np.hstack([v, n, c, uv]).astype("f4")
        self.vbo = ctx.buffer(data.tobytes())
        self.ibo = ctx.buffer(mesh.faces.astype("i4").tobytes())
        layout = [(self.vbo, "3f 3f 3f 2f", "in_pos", "in_normal", "in_color", "in_uv")]
        self.vao = ctx.vertex_array(prog, layout, self.ibo)
        self.surface_vao = None if surface_prog is None else ctx.vertex_array(surface_prog, layout, self.ibo)
        self.texture = None
        if mesh.is_textured:
            tex = np.ascontiguousarray(mesh.texture[::-1])  # GL's v axis points up
            self.texture = ctx.texture((tex.shape[1], tex.shape[0]), 3, tex.tobytes())
            self.texture.build_mipmaps()

    def release(self):
        for obj in (self.vao, self.surface_vao, self.vbo, self.ibo, self.texture):
            if obj is not None:
                obj.release()


def _release_gl(ctx, progs: tuple, meshes: dict, fbos: dict, lock) -> None:
    """Free a renderer's GL objects and its context, from whichever thread runs it (close or finaliser)."""
    with lock:
        with ctx:  # current on this thread while its objects are deleted
            for gm in meshes.values():
                gm.release()
            for fbo, attachments in fbos.values():
                fbo.release()
                for a in attachments:
                    a.release()
            for prog in progs:
                prog.release()
        meshes.clear()
        fbos.clear()
        ctx.release()  # not current on any thread now, so EGL destroys it at once


class Renderer(Closing):
    """Headless renderer of meshes at OpenCV poses.

    Parameters
    ----------
    backend : str
        moderngl back-end, ``"egl"`` (default, no display) or ``None`` for the platform default.
    raster_threads : int >= 0 or None
        Threads Mesa's software rasteriser (llvmpipe) draws with: 0 (default) draws on the calling thread; None
        leaves llvmpipe's own choice (one per core). It is the process's ``LP_NUM_THREADS``, set here when the
        environment does not set it already (the environment wins), and llvmpipe reads it once, when the
        process's first GL context is made: a later renderer shares the first one's threads. The renders are the
        same bit for bit with any count (the rasteriser draws each tile alone); the pipeline's renders are small
        (64-256 px crops), where handing each one to threads and waiting for them costs more than it gains
        (benchmarks/RESULTS.md, "Speed, seventeenth session"). Other GL drivers ignore it.

    Threads: a renderer may be used from any thread, one call at a time. Each call takes the
    renderer's lock and makes its GL context current on the calling thread for the duration of the
    call only (an EGL context can be current on one thread at a time; between calls it is current on
    none). Calls from several threads therefore run one after the other; for parallel rendering,
    build one renderer (one estimator) per thread.

    Lifetime: call :meth:`close` (or use ``with``) to free the GL context. A renderer dropped without
    ``close()`` is freed by a finaliser when it is garbage-collected (not at interpreter exit, when
    the process's memory goes anyway).
    """

    def __init__(self, *, backend: Optional[str] = "egl", raster_threads: Optional[int] = 0):
        import moderngl

        _set_raster_threads(raster_threads)
        try:
            kwargs = {"standalone": True}
            if backend:
                kwargs["backend"] = backend
            self._ctx = moderngl.create_context(**kwargs)
        except Exception as exc:
            raise RenderError(
                f"could not create an off-screen OpenGL context (backend={backend!r}): {exc}. "
                "On Debian/Ubuntu install: apt-get install libegl1 libgl1-mesa-dri libgbm1"
            ) from exc
        self._prog = self._ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self._surface_prog = self._ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_SURFACE_FRAGMENT_SHADER)
        self._meshes: dict = {}
        self._fbos: dict = {}
        self._lock = threading.RLock()
        # A new standalone context is current on the creating thread; release it there so that any
        # thread can make it current later (each call does, under the lock).
        self._ctx.__exit__(None, None, None)
        self._finalizer = weakref.finalize(self, _release_gl, self._ctx, (self._prog, self._surface_prog),
                                           self._meshes, self._fbos, self._lock)
        self._finalizer.atexit = False

    # -- resources -------------------------------------------------------------------
    def close(self) -> None:
        """Release every GL object and the context. Safe to call twice, from any thread."""
        with self._lock:
            if self._ctx is None:
                return
            self._finalizer()  # runs _release_gl once; later calls (and garbage collection) do nothing
            self._ctx = None

    @property
    def closed(self) -> bool:
        return self._ctx is None

    def _gpu_mesh(self, mesh: Mesh) -> _GpuMesh:
        key = (mesh.content_hash, id(mesh)) if not mesh.content_hash else mesh.content_hash
        gm = self._meshes.get(key)
        if gm is None:
            if len(self._meshes) > 64:  # keep GPU memory bounded on long batches
                for old in list(self._meshes.values()):
                    old.release()
                self._meshes.clear()
            gm = _GpuMesh(self._ctx, self._prog, mesh, self._surface_prog)
            self._meshes[key] = gm
        return gm

    def _fbo(self, width: int, height: int):
        fb = self._fbos.get((width, height))
        if fb is None:
            geom = self._ctx.renderbuffer((width, height), 4, dtype="f4")
            depth = self._ctx.depth_renderbuffer((width, height))
            fbo = self._ctx.framebuffer(color_attachments=[geom], depth_attachment=depth)
            fb = (fbo, (geom, depth))
            self._fbos[(width, height)] = fb
        return fb[0]

    # -- rendering -------------------------------------------------------------------
    def render(
        self,
        mesh: Mesh,
        cam_from_obj: np.ndarray,
        K: np.ndarray,
        size: tuple,
        *,
        light: Light = Light(),
        color: bool = True,
    ) -> RenderOutput:
        """Render one pose.

        Parameters
        ----------
        mesh : Mesh (mm).
        cam_from_obj : (4, 4) float, mm.
        K : (3, 3) float.
        size : (height, width) in pixels.
        light : Light, optional.
        color : bool, read back the shaded image too (False saves time when only G/depth/mask are needed;
            ``rgb`` is then None).
        """
        return self.render_many(mesh, [cam_from_obj], K, size, light=light, color=color)[0]

    def render_many(
        self,
        mesh: Mesh,
        cam_from_obj_list: Sequence[np.ndarray],
        K,
        size: tuple,
        *,
        light: Light = Light(),
        color: bool = True,
    ) -> list:
        """Render many poses of one mesh with one camera; returns a list of :class:`RenderOutput`.

        ``K`` is one (3, 3) matrix or a sequence of them, one per pose.
        """
        with self._lock:
            if self._ctx is None:
                raise ClosedError("renderer: used after close()")
            # Current on this thread for this call only (see the class docstring on threads).
            with self._ctx:
                return self._render_many(mesh, cam_from_obj_list, K, size, light=light, color=color)

    def render_surface(self, mesh: Mesh, cam_from_obj: np.ndarray, K: np.ndarray, size: tuple) -> SurfaceOutput:
        """What the shading lights at one pose (:class:`SurfaceOutput`: normals, base colour, mask); arguments as
        :meth:`render`."""
        with self._lock:
            if self._ctx is None:
                raise ClosedError("renderer: used after close()")
            with self._ctx:
                height, width = _checked_size(size)
                pose = np.asarray(cam_from_obj, dtype=np.float64)
                gm = self._gpu_mesh(mesh)
                buf = self._draw(gm, gm.surface_vao, self._surface_prog, mesh, pose, validate_K(K), (height, width))
        mask = buf[..., 3] >= 0.0
        normals = cv2.cvtColor(buf, cv2.COLOR_RGBA2RGB)
        return SurfaceOutput(normals=normals, albedo=_unpacked(buf[..., 3], mask), mask=mask)

    def _draw(self, gm: _GpuMesh, vao, prog, mesh: Mesh, pose: np.ndarray, K: np.ndarray, size: tuple) -> np.ndarray:
        """One draw of ``vao`` by ``prog`` (whose texture is bound here; its other uniforms, the light, are the
        caller's) at ``pose``; the read-back (H, W, 4) float32, cleared to (0, 0, 0, -1) where nothing was drawn.
        The context is current (the caller's lock). Every render goes through it."""
        import moderngl

        height, width = size
        fbo = self._fbo(width, height)
        fbo.use()
        self._ctx.viewport = (0, 0, width, height)
        self._ctx.enable_only(moderngl.DEPTH_TEST)  # no culling: the clip matrix mirrors y, meshes are not always closed
        prog["use_texture"].value = gm.texture is not None
        if gm.texture is not None:
            gm.texture.use(0)
            prog["tex"].value = 0
        self._set_camera(prog, mesh, pose, K, width, height)
        fbo.clear(0.0, 0.0, 0.0, -1.0, depth=1.0)
        vao.render()
        return np.frombuffer(fbo.read(components=4, dtype="f4"), dtype=np.float32).reshape(height, width, 4)

    @staticmethod
    def _set_camera(prog, mesh: Mesh, pose: np.ndarray, K: np.ndarray, width: int, height: int) -> None:
        """The camera uniforms of ``prog`` for ``pose`` (4, 4) mm and ``K``; near/far planes from the object's
        bounding sphere keep depth precision high."""
        radius = 0.5 * mesh.diameter + 1e-3
        zc = float((pose[:3, :3] @ mesh.center + pose[:3, 3])[2])
        near = max(1.0, zc - 2.0 * radius)
        far = max(near + 10.0, zc + 2.0 * radius)
        prog["clip_from_cam"].write(gl_clip_from_cv_cam(K, width, height, near, far).T.astype("f4").tobytes())
        prog["cam_from_obj"].write(pose.T.astype("f4").tobytes())

    def _render_many(self, mesh, cam_from_obj_list, K, size, *, light, color) -> list:
        height, width = _checked_size(size)
        Ks = [validate_K(k) for k in K] if np.ndim(K) == 3 else None
        K0 = validate_K(K) if Ks is None else None
        gm = self._gpu_mesh(mesh)
        prog = self._prog
        d = np.asarray(light.direction_cam, dtype=np.float64)
        prog["light_dir_cam"].value = tuple((d / max(np.linalg.norm(d), 1e-9)).tolist())
        prog["ambient"].value = float(light.ambient)
        prog["diffuse"].value = float(light.diffuse)
        prog["specular"].value = float(light.specular)
        out = []
        for i, pose in enumerate(cam_from_obj_list):
            pose = np.asarray(pose, dtype=np.float64)
            buf = self._draw(gm, gm.vao, prog, mesh, pose, K0 if Ks is None else Ks[i], (height, width))
            out.append(_decoded(buf, pose, color))
        return out


def _set_raster_threads(raster_threads: Optional[int]) -> None:
    """``LP_NUM_THREADS`` of the process set to ``raster_threads`` (int >= 0) unless already set; None: nothing.
    Mesa's llvmpipe reads it when the process's first GL context is made (see :class:`Renderer`)."""
    if raster_threads is None:
        return
    if isinstance(raster_threads, bool) or not isinstance(raster_threads, (int, np.integer)) or raster_threads < 0:
        raise InputError(f"raster_threads: expected an integer >= 0 or None, got {raster_threads!r}")
    os.environ.setdefault("LP_NUM_THREADS", str(int(raster_threads)))


def _decoded(buf: np.ndarray, pose: np.ndarray, color: bool) -> RenderOutput:
    """The RenderOutput of one read-back ``buf`` (H, W, 4) float32 (object point mm, packed colour; the clear value
    (0, 0, 0, -1) where nothing was drawn) rendered at ``pose`` (4, 4) mm; ``rgb`` None without ``color``."""
    alpha = buf[..., 3]
    mask = alpha >= 0.0
    # The clear value already holds G = 0 away from the object: a contiguous copy, no masking pass (OpenCV's
    # channel copy: the same values as NumPy's strided one, ~10x faster).
    geometry = cv2.cvtColor(buf, cv2.COLOR_RGBA2RGB)
    rgb = _unpacked(alpha, mask) if color else None
    # Depth, z of the camera-frame point, is computed from G when first asked for (RenderOutput.depth).
    return RenderOutput(rgb=rgb, geometry=geometry, mask=mask, z_row=pose[2].astype(np.float32))


def _checked_size(size) -> tuple:
    """(height, width) ints of a render ``size``, or a RenderError when either is not positive."""
    height, width = int(size[0]), int(size[1])
    if height <= 0 or width <= 0:
        raise RenderError(f"size: expected positive (height, width), got {size}")
    return height, width


def _unpacked(alpha: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR of the colours packed as r + 256 g + 65536 b in ``alpha`` (H, W) float32 (-1 where
    nothing was drawn, off ``mask`` (H, W) bool: black there)."""
    packed = np.maximum(alpha, np.float32(0.0)).astype("<i4")  # 0 off the object
    # Its little-endian bytes are (r, g, b, 0): OpenCV's channel swap gives BGR (the same bytes as shifts).
    return cv2.cvtColor(packed.view(np.uint8).reshape(mask.shape + (4,)), cv2.COLOR_RGBA2BGR)


class RenderReuse:
    """A renderer's :meth:`~Renderer.render_many` that gives back the renders of its previous call, not drawn again,
    for the poses asked for again with the same mesh, camera, size, light and colour flag; everything else is drawn
    by ``renderer`` (whose other methods it passes on). The flip check renders each pose's family on one crop, then
    its encoder term the same poses on the same crop (:meth:`~refpose_cv.estimator.PoseEstimator._flip_check`).
    The renders it keeps (one call's) are read-only: every caller gets the same arrays."""

    def __init__(self, renderer):
        self._renderer = renderer
        self._last: dict = {}

    def __getattr__(self, name):
        return getattr(self._renderer, name)

    def render_many(self, mesh, cam_from_obj_list, K, size: tuple, *, light: Light = Light(),
                    color: bool = True) -> list:
        """As :meth:`Renderer.render_many` (the same arguments and list of :class:`RenderOutput`)."""
        poses = [np.asarray(p, dtype=np.float64) for p in cam_from_obj_list]
        several = np.ndim(K) == 3
        Ks = [np.asarray(k, dtype=np.float64) for k in K] if several else [np.asarray(K, np.float64)] * len(poses)
        keys = [(id(mesh), p.tobytes(), k.tobytes(), tuple(int(v) for v in size), light, bool(color))
                for p, k in zip(poses, Ks)]
        new = [i for i, key in enumerate(keys) if key not in self._last]
        drawn = self._renderer.render_many(mesh, [poses[i] for i in new], [Ks[i] for i in new] if several else K,
                                           size, light=light, color=color) if new else []
        found = dict(zip((keys[i] for i in new), drawn))
        for out in drawn:
            for a in (out.rgb, out.geometry, out.mask):  # and the depth, when asked for (RenderOutput.depth)
                if a is not None:
                    a.flags.writeable = False
        out = [found[key] if key in found else self._last[key] for key in keys]
        self._last = dict(zip(keys, out))
        return out


@contextlib.contextmanager
def renderer_or_own(renderer: Optional[Renderer] = None) -> Iterator[Renderer]:
    """``with renderer_or_own(renderer) as r:``: the given renderer (left open), or a new one closed at the end."""
    if renderer is not None:
        yield renderer
        return
    with Renderer() as own:
        yield own
