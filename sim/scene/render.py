"""Headless pyrender rendering of a :class:`~sim.scene.scene_state.SceneState`: RGB, depth, instance
and amodal masks, with randomised lights, support/floor textures and background.

One :class:`Renderer` per worker process (it owns an EGL context; pyrender is imported when it
is created, never at module import).  It keeps every mesh it has loaded, so a YCB model is read
and converted once per process.  Per frame, :meth:`Renderer.render` makes

1. the colour pass (lights; no MSAA by default), whose depth buffer is the returned depth
   (with MSAA, a depth pass of its own);
2. one depth pass per object alone, its viewport cropped to the object's projected bounding
   box (a few ms each instead of a full-frame pass).  These give the amodal masks, and, put
   together with the colour pass's depth, the instance map: a pixel belongs to the nearest
   object when nothing else lies in front of it.  The same triangles are rasterised at the
   same pixel centres in both passes, so the instance map is consistent with the depth.
   (An instance-id pass used to do this; dropping it saves ~25 % of a frame.)

Camera convention: OpenCV (``T_world_cam``, x right, y down, z forward; pixel centres at integer
coordinates).  pyrender wants OpenGL cameras and puts pixel centres at half-integers, so poses
go through :func:`~sim.scene.camera.opencv_to_opengl` and the principal point is shifted by half a
pixel.

Shading: ``"fast"`` (default) is a Lambert + normalised Blinn-Phong shader with pyrender's
light units (it replaces pyrender's PBR fragment shader, about half the cost on a software
renderer); ``"pbr"`` keeps pyrender's own.
"""
from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from rede.core.errors import UserError
from sim.scene import textures
from sim.scene.camera import CameraIntrinsics, look_at, opencv_to_opengl
from sim.scene.render_gl import fast_program_cache, set_msaa
from sim.scene.scene_state import SceneItem, SceneState

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
BACKGROUNDS = ("color", "texture", "image")
SHADINGS = ("fast", "pbr")
ZNEAR, ZFAR = 0.05, 20.0
MAX_LIGHTS = 4              # pyrender's limit per light kind
VISIBLE_TOL = 1e-4          # relative depth tolerance: an object pixel is visible when nothing
                            # else lies more than this in front of it


class RenderError(UserError):
    """A render setting or an input file is unusable; the message names it."""


def _range(name: str, value, low: float = 0.0) -> tuple:
    lo, hi = value
    if not low <= lo <= hi:
        raise RenderError(f"RenderConfig.{name} must be a (min, max) range with {low} <= min "
                          f"<= max, got {tuple(value)}")
    return tuple(value)


@dataclass
class RenderConfig:
    width: int | None = field(default=None, metadata={
        "help": "image width; None: the intrinsics' (intrinsics are scaled)"})
    height: int | None = field(default=None, metadata={
        "help": "image height; None: the intrinsics'"})
    fx: float | None = field(default=None, metadata={"help": "override the focal length x, px"})
    fy: float | None = field(default=None, metadata={"help": "override the focal length y, px"})
    cx: float | None = field(default=None, metadata={"help": "override the principal point x, px"})
    cy: float | None = field(default=None, metadata={"help": "override the principal point y, px"})
    shading: str = field(default="fast", metadata={
        "help": "fast: Lambert + Blinn-Phong; pbr: pyrender's PBR shader (slower)",
        "choices": SHADINGS})
    msaa: int = field(default=0, metadata={
        "help": "multisample anti-aliasing samples of the colour pass (pyrender: 4); 0 is "
                "about 40 % less CPU per frame on Mesa's llvmpipe"})
    point_lights: tuple[int, int] = field(default=(1, 3), metadata={
        "help": "inclusive range of the number of point lights"})
    spot_lights: tuple[int, int] = field(default=(0, 1), metadata={
        "help": "inclusive range of the number of spot lights"})
    directional_lights: tuple[int, int] = field(default=(0, 2), metadata={
        "help": "inclusive range of the number of directional lights (at least one light)"})
    point_intensity: tuple[float, float] = field(default=(2.0, 10.0), metadata={
        "help": "point / spot light intensity range (pyrender units, falls off as 1/d^2)"})
    directional_intensity: tuple[float, float] = field(default=(1.0, 4.0), metadata={
        "help": "directional light intensity range"})
    light_distance: tuple[float, float] = field(default=(0.8, 2.0), metadata={
        "help": "distance of point and spot lights from the scene centre, m"})
    light_elevation: tuple[float, float] = field(default=(25.0, 90.0), metadata={
        "help": "elevation of the lights above the support plane, degrees"})
    color_temperature: tuple[float, float] = field(default=(2700.0, 9000.0), metadata={
        "help": "light colour temperature range, kelvin"})
    ambient: tuple[float, float] = field(default=(0.05, 0.4), metadata={
        "help": "ambient light range (grey level, linear)"})
    object_roughness: tuple[float, float] = field(default=(0.4, 1.0), metadata={
        "help": "per-scene roughness range of the objects' materials"})
    randomize_support_texture: bool = field(default=True, metadata={
        "help": "give the support a random procedural texture per scene"})
    floor: bool = field(default=True, metadata={"help": "draw a floor plane under the support"})
    floor_size: float = field(default=4.0, metadata={"help": "floor plane side, m"})
    randomize_floor_texture: bool = field(default=True, metadata={
        "help": "random procedural floor texture per scene (else a random colour)"})
    texture_size: int = field(default=256, metadata={"help": "procedural texture side, px"})
    background: str = field(default="texture", metadata={
        "help": "what shows where nothing is drawn: color, texture (procedural) or image",
        "choices": BACKGROUNDS})
    background_dir: Path | None = field(default=None, metadata={
        "help": "folder of background images (for background=image)"})

    def __post_init__(self):
        if self.msaa not in (0, 2, 4, 8):
            raise RenderError(f"RenderConfig.msaa must be 0, 2, 4 or 8, got {self.msaa!r}")
        if self.shading not in SHADINGS:
            raise RenderError(f"RenderConfig.shading must be one of {SHADINGS}, got "
                              f"{self.shading!r}")
        if self.background not in BACKGROUNDS:
            raise RenderError(f"RenderConfig.background must be one of {BACKGROUNDS}, got "
                              f"{self.background!r}")
        if self.background == "image":
            if self.background_dir is None:
                raise RenderError("RenderConfig.background=image needs background_dir")
            _image_files(str(self.background_dir))        # raises if there are none
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise RenderError(f"RenderConfig.{name} must be positive, got {v}")
        for name in ("point_lights", "spot_lights", "directional_lights"):
            setattr(self, name, _range(name, getattr(self, name)))
            if getattr(self, name)[1] > MAX_LIGHTS:
                raise RenderError(f"RenderConfig.{name}: at most {MAX_LIGHTS} lights of a kind, "
                                  f"got {getattr(self, name)}")
        for name in ("point_intensity", "directional_intensity", "ambient",
                     "object_roughness", "light_distance"):
            setattr(self, name, _range(name, getattr(self, name)))
        self.light_elevation = _range("light_elevation", self.light_elevation, -90.0)
        self.color_temperature = _range("color_temperature", self.color_temperature, 1000.0)
        if self.floor_size <= 0 or self.texture_size < 2:
            raise RenderError(f"RenderConfig.floor_size must be > 0 and texture_size >= 2, got "
                              f"{self.floor_size}, {self.texture_size}")


@dataclass
class RenderOutput:
    rgb: np.ndarray          # (H, W, 3) uint8
    depth: np.ndarray        # (H, W) float32, metres along the optical axis, 0 = nothing
    inst: np.ndarray         # (H, W) int16, index into state.objects of the visible object, -1 else
    amodal: np.ndarray       # (n_objects, H, W) bool, full silhouettes (ignoring occluders)
    K: np.ndarray            # (3, 3) intrinsics used
    T_world_cam: np.ndarray  # (4, 4) camera pose (OpenCV convention)
    timings: dict = field(default_factory=dict)  # seconds per stage: rgb, seg, amodal


# ----------------------------------------------------------------------------- pure helpers

def kelvin_to_rgb(kelvin: float) -> np.ndarray:
    """(3,) RGB in [0, 1] (max channel 1) of a black body at ``kelvin`` (Tanner Helland's fit,
    1000-40000 K)."""
    t = np.clip(kelvin, 1000.0, 40000.0) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = (99.4708025861 * np.log(t) - 161.1195681661 if t <= 66
         else 288.1221695283 * (t - 60) ** -0.0755148492)
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    rgb = np.clip([r, g, b], 0.0, 255.0)
    return rgb / rgb.max()


def gl_intrinsics(K: np.ndarray, u0: int = 0, v0: int = 0) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) for ``pyrender.IntrinsicsCamera`` rendering the OpenCV camera K (3, 3)
    into a viewport whose top-left pixel is image pixel (u0, v0): pyrender's pixel centres
    sit at half-integers, OpenCV's at integers."""
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5 - u0, float(K[1, 2]) + 0.5 - v0


def projected_box(points_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                  margin: int = 1) -> tuple[int, int, int, int] | None:
    """Pixel box (u0, v0, u1, v1), inclusive-exclusive and clipped to the image, holding the
    projections of camera-frame points (N, 3) plus ``margin`` px; the whole image if a point
    is behind the near plane; None if the box misses the image."""
    z = points_cam[:, 2]
    if np.any(z <= ZNEAR):
        return 0, 0, width, height
    uv = points_cam[:, :2] / z[:, None] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
    (umin, vmin), (umax, vmax) = uv.min(0), uv.max(0)
    u0, v0 = max(int(np.floor(umin)) - margin, 0), max(int(np.floor(vmin)) - margin, 0)
    u1 = min(int(np.ceil(umax)) + margin + 1, width)
    v1 = min(int(np.ceil(vmax)) + margin + 1, height)
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1


# ----------------------------------------------------------------------------- mesh loading

@lru_cache(maxsize=128)
def load_trimesh(path: str, scale: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> tuple:
    """The visual geometry of a mesh file as a tuple of ``trimesh.Trimesh`` (textures kept),
    scaled per axis, cached per process.  Callers must not modify the result."""
    import trimesh
    try:
        with warnings.catch_warnings():   # trimesh casts NaN uv while merging OBJ vertices
            warnings.filterwarnings("ignore", "invalid value encountered in cast", RuntimeWarning)
            loaded = trimesh.load(path)
    except Exception as e:  # noqa: BLE001 - trimesh raises many kinds
        raise RenderError(f"cannot read mesh {path}: {e}") from None
    geoms = loaded.dump(concatenate=False) if isinstance(loaded, trimesh.Scene) else [loaded]
    geoms = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not geoms:
        raise RenderError(f"mesh {path} has no triangles")
    if tuple(scale) != (1.0, 1.0, 1.0):
        S = np.diag([*map(float, scale), 1.0])
        for g in geoms:
            g.apply_transform(S)
    return tuple(geoms)


def item_meshes(item: SceneItem) -> tuple:
    """The trimesh geometry (metres, mesh frame) drawn for a scene item."""
    if item.spec is not None and tuple(item.scale) == (float(item.spec.scale),) * 3:
        try:
            from sim.scene.objects import load_mesh
        except ImportError:  # pragma: no cover - older sim.scene.objects
            load_mesh = None
        if load_mesh is not None and Path(item.spec.mesh_path) == Path(item.mesh_path):
            return (load_mesh(item.spec),)
    return load_trimesh(str(item.mesh_path), tuple(float(s) for s in item.scale))


def _has_texture(mesh) -> bool:
    vis = mesh.visual
    return (getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None
            and getattr(getattr(vis, "material", None), "image", None) is not None)


# ----------------------------------------------------------------------------- the renderer

class Renderer:
    """Renders scenes with one offscreen pyrender context; create it inside the worker."""

    def __init__(self, intrinsics: CameraIntrinsics | None = None,
                 cfg: RenderConfig | None = None):
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        import pyrender
        self._pr = pyrender
        self.cfg = cfg = cfg or RenderConfig()
        intr = intrinsics or CameraIntrinsics()
        if (cfg.width or intr.width) != intr.width or (cfg.height or intr.height) != intr.height:
            intr = intr.scaled(cfg.width or intr.width, cfg.height or intr.height)
        self.intrinsics = intr.with_overrides(fx=cfg.fx, fy=cfg.fy, cx=cfg.cx, cy=cfg.cy)
        self.width, self.height = self.intrinsics.width, self.intrinsics.height
        self._gl = pyrender.OffscreenRenderer(self.width, self.height)
        set_msaa(self._gl._renderer, cfg.msaa)
        if cfg.shading == "fast":
            self._gl._renderer._program_cache = fast_program_cache()
        self._meshes: dict = {}   # (path, scale, rgba, spec) -> (pyrender.Mesh, (V, 3) vertices)
        self._scene = None
        self._state: SceneState | None = None

    # -- lifetime
    def close(self) -> None:
        """Free the GL context (also on garbage collection).  pyrender's own clean-up
        terminates the EGL display, which all contexts of the process share, so it would
        break any other live renderer: destroy only this renderer's context."""
        gl, self._gl = getattr(self, "_gl", None), None
        if gl is None:
            return
        platform = gl._platform
        display = getattr(platform, "_egl_display", None)
        if display is None:                       # not EGL
            gl.delete()
            return
        from OpenGL import EGL
        platform.make_current()
        gl._renderer.delete()
        EGL.eglMakeCurrent(display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
        EGL.eglDestroyContext(display, platform._egl_context)
        # leave the display initialised; make pyrender's __del__ hooks no-ops
        platform._egl_context = platform._egl_display = None
        gl._renderer = gl._platform = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- scene building
    def _cached_mesh(self, item: SceneItem):
        """(pyrender mesh, (V, 3) vertices) of an item with its own visuals (colour ``rgba``
        multiplies the texture, or replaces the colour of an untextured mesh)."""
        rgba = None if item.rgba is None else tuple(float(c) for c in item.rgba)
        key = (str(item.mesh_path), tuple(float(s) for s in item.scale), rgba,
               item.spec.name if item.spec is not None else None)
        hit = self._meshes.get(key)
        if hit is None:
            pr = self._pr
            prims = []
            geoms = item_meshes(item)
            for tm in geoms:
                m = pr.Mesh.from_trimesh(tm, smooth=not _face_colours(tm))
                for p in m.primitives:
                    mat = p.material
                    if isinstance(mat, pr.MetallicRoughnessMaterial):
                        mat.metallicFactor = 0.0
                        if mat.baseColorTexture is not None:
                            mat.baseColorFactor = np.array(rgba or (1.0, 1.0, 1.0, 1.0))
                        elif rgba is not None:
                            mat.baseColorFactor = np.array(rgba)
                        if mat.baseColorFactor[3] >= 1.0:
                            mat.alphaMode = "OPAQUE"
                    prims.append(p)
            verts = np.concatenate([np.asarray(g.vertices, np.float64) for g in geoms])
            hit = pr.Mesh(prims), verts
            self._meshes[key] = hit
        return hit

    def _textured_mesh(self, meshes: tuple, image: np.ndarray, tile: float | None = None):
        """pyrender mesh of the given geometry with a new texture: the meshes' own uv if
        textured, else a planar xy projection (``tile`` metres per texture repeat)."""
        pr = self._pr
        tex = pr.Texture(source=image, source_channels="RGB")
        mat = pr.MetallicRoughnessMaterial(baseColorTexture=tex, metallicFactor=0.0,
                                           roughnessFactor=0.8, alphaMode="OPAQUE")
        prims = []
        for tm in meshes:
            if _has_texture(tm) and tile is None:
                uv = np.asarray(tm.visual.uv, np.float32)
            else:
                span = tile or float(np.max(np.ptp(tm.vertices[:, :2], axis=0)) or 1.0)
                uv = (np.asarray(tm.vertices[:, :2]) / span).astype(np.float32)
            prims.append(pr.Primitive(positions=np.asarray(tm.vertices, np.float32),
                                      normals=np.asarray(tm.vertex_normals, np.float32),
                                      texcoord_0=uv, indices=np.asarray(tm.faces, np.uint32),
                                      material=mat))
        return pr.Mesh(prims)

    def _floor_mesh(self, z: float, center_xy: np.ndarray, rng: np.random.Generator):
        import trimesh
        h = self.cfg.floor_size / 2
        x, y = center_xy
        quad = trimesh.Trimesh(vertices=[[x - h, y - h, z], [x + h, y - h, z], [x + h, y + h, z],
                                         [x - h, y + h, z]], faces=[[0, 1, 2], [0, 2, 3]],
                               process=False)
        if self.cfg.randomize_floor_texture:
            image = textures.random_texture(rng, (self.cfg.texture_size,) * 2)
        else:
            image = textures.solid(rng, (2, 2))
        return self._textured_mesh((quad,), image, tile=float(rng.uniform(0.3, 1.5)))

    def _background_image(self, rng: np.random.Generator) -> np.ndarray | None:
        cfg = self.cfg
        if cfg.background == "color":
            return None
        if cfg.background == "texture":
            img = textures.random_texture(rng, (cfg.texture_size,) * 2)
        else:
            files = _image_files(str(cfg.background_dir))
            path = files[int(rng.integers(len(files)))]
            img = cv2.imread(path, cv2.IMREAD_COLOR)
            if img is None:
                raise RenderError(f"cannot read background image {path}")
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_LINEAR)

    def _add_lights(self, scene, center: np.ndarray, rng: np.random.Generator) -> None:
        pr, cfg = self._pr, self.cfg
        counts = [int(rng.integers(lo, hi + 1)) for lo, hi in
                  (cfg.point_lights, cfg.spot_lights, cfg.directional_lights)]
        if sum(counts) == 0:
            counts[2] = 1
        for kind, n in zip(("point", "spot", "directional"), counts):
            for _ in range(n):
                color = kelvin_to_rgb(rng.uniform(*cfg.color_temperature))
                elev = np.deg2rad(rng.uniform(*cfg.light_elevation))
                azim = rng.uniform(0, 2 * np.pi)
                dist = rng.uniform(*cfg.light_distance)
                eye = center + dist * np.array([np.cos(elev) * np.cos(azim),
                                                np.cos(elev) * np.sin(azim), np.sin(elev)])
                pose = opencv_to_opengl(look_at(eye, center))   # lights shine along -z
                if kind == "point":
                    light = pr.PointLight(color=color, intensity=rng.uniform(*cfg.point_intensity))
                elif kind == "spot":
                    outer = rng.uniform(np.pi / 8, np.pi / 3)
                    light = pr.SpotLight(color=color, intensity=rng.uniform(*cfg.point_intensity),
                                         innerConeAngle=outer * rng.uniform(0.2, 0.8),
                                         outerConeAngle=outer)
                else:
                    light = pr.DirectionalLight(color=color,
                                                intensity=rng.uniform(*cfg.directional_intensity))
                scene.add(light, pose=pose)

    def set_scene(self, state: SceneState, rng: np.random.Generator) -> None:
        """(Re)build the drawn scene: every item at its pose, the floor, lights, background."""
        pr, cfg = self._pr, self.cfg
        bg = textures.random_colour(rng)
        scene = pr.Scene(bg_color=np.append(bg, 1.0),
                         ambient_light=np.full(3, rng.uniform(*cfg.ambient)))
        self._obj_nodes, self._obj_vertices, others = [], [], []
        for item in state.items:
            if item.kind == "support" and cfg.randomize_support_texture:
                mesh = self._textured_mesh(item_meshes(item),
                                           textures.random_texture(rng, (cfg.texture_size,) * 2))
            else:
                mesh, verts = self._cached_mesh(item)
            if item.kind == "object":
                rough = rng.uniform(*cfg.object_roughness)
                for p in mesh.primitives:
                    if isinstance(p.material, pr.MetallicRoughnessMaterial):
                        p.material.roughnessFactor = rough
            node = scene.add(mesh, pose=item.pose)
            if item.kind == "object":
                self._obj_nodes.append(node)
                self._obj_vertices.append(verts)
            else:
                others.append(node)
        floor_ref = [it for it in state.items if it.kind == "support"] or state.items
        if cfg.floor and floor_ref:
            z = min(_world_bounds(it)[0, 2] for it in floor_ref) - 1e-3
            center = state.center()[:2]
            others.append(scene.add(self._floor_mesh(z, center, rng)))
        self._add_lights(scene, state.center(), rng)
        cache = self._gl._renderer._program_cache
        if hasattr(cache, "light_counts"):
            cache.light_counts = (len(scene.directional_light_nodes), len(scene.spot_light_nodes),
                                  len(scene.point_light_nodes))
        self._camera = pr.IntrinsicsCamera(*gl_intrinsics(self.intrinsics.K), znear=ZNEAR,
                                           zfar=ZFAR)
        self._cam_node = scene.add(self._camera, pose=np.eye(4))
        self._all_nodes = {n: (0, 0, 0) for n in self._obj_nodes + others}
        self._background = self._background_image(rng)
        if self._background is not None:
            scene.bg_color = np.append(self._background.reshape(-1, 3).mean(0) / 255.0, 1.0)
        self._scene, self._state = scene, state

    # -- rendering
    def _set_camera(self, K: np.ndarray, u0: int = 0, v0: int = 0) -> None:
        cam = self._camera
        cam.fx, cam.fy, cam.cx, cam.cy = gl_intrinsics(K, u0, v0)

    def render(self, T_world_cam: np.ndarray, K: np.ndarray | None = None) -> RenderOutput:
        """Render the current scene from ``T_world_cam`` (4, 4), OpenCV convention; ``K``
        (3, 3) overrides the intrinsics for this frame (same image size)."""
        if self._scene is None:
            raise RuntimeError("Renderer.render called before set_scene")
        pr, scene = self._pr, self._scene
        K = self.intrinsics.K if K is None else np.asarray(K, float)
        T_world_cam = np.asarray(T_world_cam, float)
        scene.set_pose(self._cam_node, opencv_to_opengl(T_world_cam))
        self._set_camera(K)
        t0 = time.perf_counter()
        rgb, depth = self._gl.render(scene)
        if self.cfg.msaa:   # a multisampled depth buffer resolves to other depths at edges
            depth = self._gl.render(scene, pr.RenderFlags.SEG | pr.RenderFlags.DEPTH_ONLY,
                                    self._all_nodes)
        rgb, depth = np.array(rgb), np.asarray(depth, np.float32)
        if self._background is not None:
            empty = depth <= 0
            rgb[empty] = self._background[empty]
        t1 = time.perf_counter()
        amodal, inst = self._object_passes(T_world_cam, K, depth)
        t2 = time.perf_counter()
        return RenderOutput(rgb=rgb, depth=depth, inst=inst, amodal=amodal, K=K,
                            T_world_cam=T_world_cam,
                            timings={"rgb": t1 - t0, "objects": t2 - t1})

    def amodal_masks(self, T_world_cam: np.ndarray, K: np.ndarray | None = None) -> np.ndarray:
        """(n_objects, H, W) bool: each object's silhouette alone (no occluders), rendered in a
        depth pass whose viewport is cropped to its projected bounding box."""
        K = self.intrinsics.K if K is None else np.asarray(K, float)
        return self._object_passes(T_world_cam, K)[0]

    def _object_passes(self, T_world_cam: np.ndarray, K: np.ndarray,
                       scene_depth: np.ndarray | None = None) -> tuple:
        """One depth pass per object alone, its viewport cropped to the object's projected box.

        Returns the amodal masks (n, H, W) bool and, given the scene's depth (H, W) from the
        colour pass, the instance map (H, W) int16: at each pixel the nearest object, where
        nothing else (support, floor, distractor) lies in front of it.  Both passes rasterise
        the same triangles at the same pixel centres, so the depths agree to ~1e-7 relative;
        ``VISIBLE_TOL`` absorbs that.
        """
        pr, scene, gl = self._pr, self._scene, self._gl
        T_cam_world = np.linalg.inv(np.asarray(T_world_cam, float))
        scene.set_pose(self._cam_node, opencv_to_opengl(T_world_cam))
        H, W = self.height, self.width
        amodal = np.zeros((len(self._obj_nodes), H, W), bool)
        nearest = np.full((H, W), np.inf, np.float32)
        index = np.full((H, W), -1, np.int16)
        flags = pr.RenderFlags.SEG | pr.RenderFlags.DEPTH_ONLY
        try:
            for i, (node, verts) in enumerate(zip(self._obj_nodes, self._obj_vertices)):
                T = T_cam_world @ scene.get_pose(node)
                box = projected_box(verts @ T[:3, :3].T + T[:3, 3], K, W, H)
                if box is None:
                    continue
                u0, v0, u1, v1 = box
                gl.viewport_width, gl.viewport_height = u1 - u0, v1 - v0
                self._set_camera(K, u0, v0)
                d = gl.render(scene, flags, {node: (255, 255, 255)})
                hit = d > 0
                amodal[i, v0:v1, u0:u1] = hit
                near = nearest[v0:v1, u0:u1]
                closer = hit & (d < near)
                near[closer] = d[closer]
                index[v0:v1, u0:u1][closer] = i
        finally:
            gl.viewport_width, gl.viewport_height = W, H
            self._set_camera(K)
        if scene_depth is None:
            return amodal, None
        front = np.where(scene_depth > 0, scene_depth, np.inf) * (1.0 + VISIBLE_TOL)
        inst = np.where(nearest <= front, index, np.int16(-1)).astype(np.int16)
        return amodal, inst

    def object_depth(self, index: int, T_world_cam: np.ndarray,
                     K: np.ndarray | None = None) -> np.ndarray:
        """(H, W) float32 full-frame depth of object ``index`` alone (a reference pass)."""
        pr = self._pr
        K = self.intrinsics.K if K is None else np.asarray(K, float)
        self._scene.set_pose(self._cam_node, opencv_to_opengl(T_world_cam))
        self._set_camera(K)
        return self._gl.render(self._scene, pr.RenderFlags.SEG | pr.RenderFlags.DEPTH_ONLY,
                               {self._obj_nodes[index]: (255, 255, 255)})


def _face_colours(tm) -> bool:
    return getattr(tm.visual, "kind", None) == "face"


def _world_bounds(item: SceneItem) -> np.ndarray:
    """(2, 3) world-frame axis-aligned bounds of an item's mesh."""
    v = np.concatenate([np.asarray(m.vertices) for m in item_meshes(item)])
    w = v @ item.pose[:3, :3].T + item.pose[:3, 3]
    return np.stack([w.min(0), w.max(0)])


@lru_cache(maxsize=8)
def _image_files(folder: str) -> tuple[str, ...]:
    files = sorted(str(p) for p in Path(folder).iterdir()
                   if p.suffix.lower() in IMAGE_SUFFIXES) if Path(folder).is_dir() else []
    if not files:
        raise RenderError(f"background_dir {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return tuple(files)
