"""Rendering: geometric consistency of depth / masks with the meshes, and the textures.

One renderer and one scene for the module (a Renderer costs about a second to create): a
tray with three upright YCB objects seen from the front, the soup can in front of the cracker
box, the mug on its own.
"""
from pathlib import Path

import cv2
import numpy as np
import pybullet_data
import pytest
from scipy.spatial import cKDTree

from rede.core.transforms import backproject_depth as backproject
from rede.core.transforms import project
from sim.scene import textures
from sim.scene.camera import CameraIntrinsics, look_at
from sim.scene.render import (
    RenderConfig,
    RenderError,
    kelvin_to_rgb,
    load_trimesh,
    projected_box,
)
from sim.scene.scene_state import SceneItem, SceneState

TRAY = Path(pybullet_data.getDataPath()) / "tray" / "tray_textured.obj"
TRAY_FLOOR_Z = 0.005              # top of the tray's floor at scale 0.5
BOX, CAN, MUG = 0, 1, 2           # indices into state.objects


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _upright(path: Path, xy, yaw_deg: float) -> SceneItem:
    """The mesh standing on the tray floor, its bounding-box centre above ``xy``."""
    m = load_trimesh(str(path))[0]
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    centre = T[:3, :3] @ m.bounds.mean(0)
    T[:3, 3] = [xy[0] - centre[0], xy[1] - centre[1], TRAY_FLOOR_Z - m.bounds[0, 2]]
    return SceneItem("object", path, T)


@pytest.fixture(scope="module")
def scene(ycb_dir):
    mesh = lambda name: ycb_dir / name / "google_16k" / "textured.obj"  # noqa: E731
    state = SceneState([
        SceneItem("support", TRAY, np.eye(4), scale=(0.5, 0.5, 0.5)),
        _upright(mesh("003_cracker_box"), (0.0, 0.08), 90),
        _upright(mesh("005_tomato_soup_can"), (0.0, -0.04), 0),
        _upright(mesh("025_mug"), (0.15, -0.08), 30),
    ])
    T_world_cam = look_at(np.array([0.0, -0.75, 0.62]), np.array([0.04, 0.0, 0.07]))
    return state, T_world_cam


@pytest.fixture(scope="module")
def renderer():
    from sim.scene.render import Renderer
    r = Renderer(CameraIntrinsics(), RenderConfig())
    yield r
    r.close()


@pytest.fixture(scope="module")
def frame(renderer, scene):
    state, T = scene
    renderer.set_scene(state, np.random.default_rng(0))
    return renderer.render(T)


def test_outputs(frame, scene):
    state, _ = scene
    H, W = 480, 640
    assert frame.rgb.shape == (H, W, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (H, W) and frame.depth.dtype == np.float32
    assert frame.inst.shape == (H, W) and frame.inst.dtype == np.int16
    assert frame.amodal.shape == (len(state.objects), H, W) and frame.amodal.dtype == bool
    assert set(np.unique(frame.inst)) == {-1, BOX, CAN, MUG}
    assert np.all(frame.depth[frame.inst >= 0] > 0)
    assert frame.depth.max() < 3.0 and (frame.depth > 0).mean() > 0.9   # floor under all
    assert frame.rgb.std() > 10                                         # not a blank image


def test_depth_lies_on_the_object_surfaces(frame, scene):
    """Back-projected depth inside each visible mask hits that object's mesh (< 2 mm)."""
    state, T_world_cam = scene
    for i, item in enumerate(state.objects):
        mesh = load_trimesh(str(item.mesh_path))[0]
        samples = mesh.sample(300_000, seed=i)
        tree = cKDTree(np.concatenate([samples, mesh.vertices]))
        pts = backproject(frame.depth, frame.K, frame.inst == i)
        assert len(pts) > 500
        T_mesh_cam = np.linalg.inv(item.pose) @ T_world_cam
        p_mesh = pts @ T_mesh_cam[:3, :3].T + T_mesh_cam[:3, 3]
        dist, _ = tree.query(p_mesh)
        assert np.median(dist) < 0.002, (item.mesh_path, np.median(dist))
        # and the mesh centre projects inside the object's visible pixels' box
        c_cam = np.linalg.inv(T_world_cam) @ item.pose @ np.append(mesh.bounds.mean(0), 1)
        u, v = project(c_cam[:3], frame.K)
        vs, us = np.nonzero(frame.inst == i)
        assert us.min() <= u <= us.max() and vs.min() <= v <= vs.max()


def test_amodal_masks_match_full_frame_silhouettes(frame, scene, renderer):
    state, T_world_cam = scene
    for i in range(len(state.objects)):
        reference = renderer.object_depth(i, T_world_cam) > 0
        assert _iou(frame.amodal[i], reference) > 0.98
        assert not (frame.inst == i)[~frame.amodal[i]].any()     # visible within amodal
    # the mug stands alone: what is seen is the whole silhouette
    assert _iou(frame.amodal[MUG], frame.inst == MUG) > 0.9


def test_occluded_object_amodal_is_strictly_larger(frame):
    visible, amodal = frame.inst == BOX, frame.amodal[BOX]
    assert not (visible & ~amodal).any()
    hidden = amodal & ~visible
    assert hidden.sum() > 0.05 * amodal.sum()
    assert (frame.inst[hidden] == CAN).mean() > 0.9               # hidden by the can


def test_same_seed_same_image(renderer, scene, frame):
    state, T = scene
    renderer.set_scene(state, np.random.default_rng(0))
    again = renderer.render(T)
    assert np.array_equal(again.rgb, frame.rgb) and np.array_equal(again.inst, frame.inst)
    renderer.set_scene(state, np.random.default_rng(1))         # other lights and textures
    other = renderer.render(T)
    assert np.array_equal(other.inst, frame.inst)
    assert np.allclose(other.depth, frame.depth, atol=1e-5)
    assert np.abs(other.rgb.astype(int) - frame.rgb).mean() > 5


def test_projected_box():
    K = CameraIntrinsics().K
    pts = np.array([[0.0, 0.0, 1.0], [0.05, 0.02, 1.0]])
    u0, v0, u1, v1 = projected_box(pts, K, 640, 480, margin=0)
    uv = project(pts, K)
    assert u0 <= uv[:, 0].min() and uv[:, 0].max() < u1
    assert v0 <= uv[:, 1].min() and uv[:, 1].max() < v1
    assert projected_box(pts + [5.0, 0, 0], K, 640, 480) is None          # off the image
    assert projected_box(pts - [0, 0, 1.0], K, 640, 480) == (0, 0, 640, 480)  # behind


def test_kelvin_to_rgb_warm_to_cold():
    warm, day, cold = kelvin_to_rgb(2700), kelvin_to_rgb(6600), kelvin_to_rgb(10000)
    assert warm[0] == 1 and warm[2] < 0.6
    assert np.allclose(day, 1, atol=0.02)
    assert cold[2] == 1 and cold[0] < 0.9


@pytest.mark.parametrize("kwargs", [dict(shading="raytrace"), dict(background="image"),
                                    dict(point_lights=(3, 1)), dict(point_lights=(0, 9)),
                                    dict(ambient=(-1, 0.2)), dict(msaa=3)])
def test_bad_render_config_is_a_user_error(kwargs):
    with pytest.raises(RenderError):
        RenderConfig(**kwargs)


@pytest.mark.parametrize("kind", textures.KINDS)
def test_textures(kind):
    a = textures.random_texture(np.random.default_rng(0), (64, 48), kinds=(kind,))
    b = textures.random_texture(np.random.default_rng(0), (64, 48), kinds=(kind,))
    c = textures.random_texture(np.random.default_rng(1), (64, 48), kinds=(kind,))
    assert a.shape == (64, 48, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    if kind != "solid":
        assert a.reshape(-1, 3).std(0).max() > 5      # a pattern, not one colour


def test_pixel_centres_follow_the_opencv_convention(renderer, tmp_path):
    """A plate facing the camera covers exactly the pixels whose integer centres (u, v) fall
    inside its projection (edges at quarter pixels: half a pixel off would add or drop a
    row / column)."""
    import trimesh
    K = renderer.intrinsics.K
    u_a, u_b, v_a, v_b = 280.25, 350.75, 200.25, 260.75
    depth = 0.995                                        # plate's top face, metres
    x_a, x_b = (np.array([u_a, u_b]) - K[0, 2]) * depth / K[0, 0]
    y_a, y_b = (np.array([v_a, v_b]) - K[1, 2]) * depth / K[1, 1]
    path = tmp_path / "plate.obj"
    trimesh.creation.box(extents=(x_b - x_a, y_b - y_a, 0.01)).export(path)
    # camera 1 m above the origin looking down: x_cam = x_world, y_cam = -y_world
    T_world_cam = np.diag([1.0, -1.0, -1.0, 1.0])
    T_world_cam[2, 3] = 1.0
    pose = np.eye(4)
    pose[:3, 3] = [(x_a + x_b) / 2, -(y_a + y_b) / 2, 0.0]
    state = SceneState([SceneItem("object", path, pose, rgba=(0.8, 0.2, 0.2, 1.0))])
    renderer.set_scene(state, np.random.default_rng(0))
    out = renderer.render(T_world_cam)
    vv, uu = np.mgrid[0:480, 0:640]
    expected = (uu > u_a) & (uu < u_b) & (vv > v_a) & (vv < v_b)
    assert np.array_equal(out.inst == 0, expected)
    assert np.array_equal(out.amodal[0], expected)
    assert np.allclose(out.depth[expected], depth, atol=1e-4)


def test_background_images_and_scaled_image_size(scene, tmp_path):
    import cv2

    from sim.scene.render import Renderer
    colour = (10, 200, 30)
    cv2.imwrite(str(tmp_path / "bg.png"), np.full((50, 70, 3), colour[::-1], np.uint8))  # BGR
    with pytest.raises(RenderError):
        RenderConfig(background="image", background_dir=tmp_path / "missing")
    cfg = RenderConfig(width=160, height=120, floor=False, background="image",
                       background_dir=tmp_path)
    state, T = scene
    with Renderer(CameraIntrinsics(), cfg) as r:
        assert r.intrinsics == CameraIntrinsics().scaled(160, 120)
        r.set_scene(state, np.random.default_rng(0))
        out = r.render(T)
    assert out.rgb.shape == (120, 160, 3) and out.amodal.shape == (3, 120, 160)
    empty = out.depth == 0
    assert 0.02 < empty.mean() < 0.9
    assert np.all(out.rgb[empty] == colour)
    assert set(np.unique(out.inst)) == {-1, BOX, CAN, MUG}


def test_msaa_only_changes_the_colour_at_edges(renderer, scene, frame):
    """msaa=4 (pyrender's own) and the default 0 give the same labels and depth; colours
    differ only along silhouette edges."""
    from sim.scene.render import Renderer
    state, T = scene
    with Renderer(CameraIntrinsics(), RenderConfig(msaa=4)) as r4:
        r4.set_scene(state, np.random.default_rng(0))
        out4 = r4.render(T)
    np.testing.assert_array_equal(out4.inst, frame.inst)
    np.testing.assert_allclose(out4.depth, frame.depth, atol=1e-4)
    diff = np.abs(out4.rgb.astype(int) - frame.rgb.astype(int)).max(-1) > 8
    edges = cv2.dilate(cv2.Canny(frame.inst.astype(np.uint8) * 40, 1, 1), np.ones((3, 3), np.uint8)) > 0
    assert diff.any(), "4x MSAA should smooth some edge pixels"
    assert (diff & ~edges).mean() < 0.01


def test_instance_map_is_the_nearest_object_with_nothing_in_front(frame, scene, renderer):
    """Against full-frame reference passes of each object alone: a pixel shows the nearest
    object (the can in front of the box), unless something else lies in front of it."""
    state, T_world_cam = scene
    renderer.set_scene(state, np.random.default_rng(0))
    frame = renderer.render(T_world_cam)
    ref = np.stack([renderer.object_depth(i, T_world_cam) for i in range(len(state.objects))])
    d = np.where(ref > 0, ref, np.inf)
    scene_depth = np.where(frame.depth > 0, frame.depth, np.inf)
    expected = np.where(d.min(0) <= scene_depth * (1 + 1e-4), d.argmin(0), -1)
    assert (expected != frame.inst).mean() < 1e-4
    assert len(np.unique(d.argmin(0)[np.isfinite(d.min(0))])) == 3     # all three overlap


def test_a_distractor_in_front_hides_an_object(ycb_dir, renderer, tmp_path):
    """A plate (a distractor) over half of a can seen from above: those pixels are not the
    can's, though its amodal mask still covers them."""
    import trimesh
    T_world_cam = np.diag([1.0, -1.0, -1.0, 1.0])
    T_world_cam[2, 3] = 1.0                              # 1 m above the origin, looking down
    can = _upright(ycb_dir / "005_tomato_soup_can" / "google_16k" / "textured.obj", (0.0, 0.0), 0)
    path = tmp_path / "plate.obj"
    trimesh.creation.box(extents=(0.1, 0.2, 0.005)).export(path)
    plate = np.eye(4)
    plate[:3, 3] = [0.05, 0.0, 0.2]                      # covers x > 0, above the can's top
    renderer.set_scene(SceneState([can]), np.random.default_rng(0))
    alone = renderer.render(T_world_cam)
    renderer.set_scene(SceneState([can, SceneItem("distractor", path, plate, rgba=(0.2, 0.8, 0.2, 1))]),
                       np.random.default_rng(0))
    covered = renderer.render(T_world_cam)
    left = np.arange(640)[None, :] < renderer.intrinsics.K[0, 2]   # image u < cx: world x < 0
    assert (alone.inst == 0).sum() > 1000 and np.array_equal(alone.amodal, covered.amodal)
    assert np.array_equal(covered.inst == 0, (alone.inst == 0) & left)


def test_pyrender_internals_that_sim_render_patches():
    """sim/scene/render.py relies on pyrender 0.1.45's internals (pinned in pyproject.toml); this
    fails with the name of what changed, before a render goes wrong in a less obvious way."""
    import inspect
    from pathlib import Path

    import pyrender
    import pyrender.offscreen
    import pyrender.renderer as pr_renderer
    from pyrender.platforms import egl
    from pyrender.shader_program import ShaderProgramCache

    def need(ok, what):
        assert ok, (f"pyrender {pyrender.__version__}: {what} changed; sim/scene/render_gl.py patches it "
                    f"(pin pyrender==0.1.45, or update sim/scene/render.py)")

    renderer_src = inspect.getsource(pr_renderer.Renderer)
    need("self._program_cache = ShaderProgramCache(" in renderer_src,
         "Renderer._program_cache (the fast shader's cache)")
    params = list(inspect.signature(ShaderProgramCache.get_program).parameters)
    need(params == ["self", "vertex_shader", "fragment_shader", "geometry_shader", "defines"],
         f"ShaderProgramCache.get_program's signature ({params})")
    need("'mesh.frag'" in renderer_src or '"mesh.frag"' in renderer_src,
         "the colour pass's fragment shader name 'mesh.frag'")
    need((Path(pyrender.__file__).parent / "shaders" / "mesh.vert").is_file(),
         "shaders/mesh.vert, which the fast fragment shader pairs with")
    configure = inspect.getsource(pr_renderer.Renderer._configure_main_framebuffer)
    need("glRenderbufferStorageMultisample" in configure
         and hasattr(pr_renderer, "glRenderbufferStorageMultisample"),
         "Renderer._configure_main_framebuffer's glRenderbufferStorageMultisample (MSAA)")
    offscreen = inspect.getsource(pyrender.offscreen.OffscreenRenderer)
    need("self._renderer" in offscreen and "self._platform" in offscreen,
         "OffscreenRenderer._renderer / _platform")
    platform = inspect.getsource(egl.EGLPlatform)
    need("self._egl_display" in platform and "self._egl_context" in platform
         and hasattr(egl.EGLPlatform, "make_current"),
         "EGLPlatform._egl_display / _egl_context / make_current (the context-only close)")
