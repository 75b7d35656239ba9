import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from sim.scene.objects import (
    ObjectSetError,
    ObjectSpec,
    default_cache_dir,
    load_mesh,
    load_objects,
    object_diameter,
    sample_surface_points,
    select_objects,
)

YCB_SYMMETRIC = {"024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp",
                 "061_foam_brick"}
LOW_RES = 10_000     # V-HACD voxels: pybullet's minimum, keeps the decompositions fast


def _parts(obj_path: Path) -> int:
    return sum(1 for line in obj_path.read_text().splitlines() if line.startswith("o "))


def _fake_ycb(root: Path, names=("002_master_chef_can", "003_cracker_box"),
              texture=True, collision=True) -> Path:
    """A YCB-layout folder with tiny box meshes (textured OBJ + MTL + PNG + vhacd STL)."""
    from PIL import Image
    for k, name in enumerate(names):
        sub = root / name / "google_16k"
        sub.mkdir(parents=True)
        box = trimesh.creation.box((0.04 + 0.01 * k, 0.05, 0.06))
        uv = np.random.default_rng(k).random((len(box.vertices), 2))
        lines = ["mtllib textured.mtl", "usemtl material_0"]
        lines += [f"v {x} {y} {z}" for x, y, z in box.vertices]
        lines += [f"vt {u} {v}" for u, v in uv]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in box.faces + 1]
        (sub / "textured.obj").write_text("\n".join(lines) + "\n")
        (sub / "textured.mtl").write_text("newmtl material_0\nmap_Kd texture_map.png\n")
        if texture:
            Image.fromarray(np.full((8, 8, 3), 40 * k, np.uint8)).save(sub / "texture_map.png")
        if collision:
            box.export(sub / "textured_vhacd.stl")
    return root


def _error(match_path: Path, fn, *args, **kwargs) -> str:
    with pytest.raises(ObjectSetError) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert str(match_path) in msg and "\n" not in msg, msg
    return msg


# ----------------------------------------------------------------------------- YCB


def test_ycb_folder_gives_21_objects_with_ycbv_ids(ycb_dir, cache_dir):
    specs = load_objects(ycb_dir, cache_dir=cache_dir)
    assert [s.obj_id for s in specs] == list(range(1, 22))
    assert {s.name for s in specs if s.symmetric} == YCB_SYMMETRIC
    meta = json.loads((ycb_dir / "objects.json").read_text())
    for s in specs:
        assert s.mass == pytest.approx(meta[s.name]["mass_kg"])
        T = s.transform_to_ycbv()
        assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)
        assert s.mesh_path.is_file() and s.scale == 1.0
        assert s.collision_path.suffix == ".obj" and s.collision_path.is_file()
    bowl = select_objects(specs, ["bowl"])[0]
    assert _parts(bowl.collision_path) > 10          # the STL's hulls, one "o" group each


def test_ycb_mesh_keeps_texture_and_samples_are_deterministic(ycb_dir, cache_dir):
    spec = select_objects(load_objects(ycb_dir, cache_dir=cache_dir), ["024_bowl"])[0]
    mesh = load_mesh(spec)
    assert isinstance(mesh.visual, trimesh.visual.TextureVisuals)
    assert mesh.visual.uv.shape == (len(mesh.vertices), 2)
    assert mesh.visual.material.image.size[0] > 0
    mesh.apply_translation([1.0, 0, 0])                  # a copy: the cache is unaffected
    assert np.allclose(load_mesh(spec).bounds, trimesh.load(spec.mesh_path, force="mesh").bounds)
    a = sample_surface_points(spec, 500, seed=3)
    assert a.shape == (500, 3) and a.dtype == np.float32
    assert np.array_equal(a, sample_surface_points(spec, 500, seed=3))
    assert not np.array_equal(a, sample_surface_points(spec, 500, seed=4))
    lo, hi = mesh.bounds - [1.0, 0, 0]
    assert np.all(a >= lo - 1e-6) and np.all(a <= hi + 1e-6)
    assert 0.12 < object_diameter(spec) < 0.25          # the bowl is ~16 cm across


def test_ycb_layout_without_objects_json_numbers_folders_in_order(tmp_path, cache_dir):
    root = _fake_ycb(tmp_path / "ycb", names=("010_b", "002_a"))
    specs = load_objects(root, cache_dir=cache_dir)
    assert [(s.obj_id, s.name) for s in specs] == [(1, "002_a"), (2, "010_b")]
    assert all(s.T_to_ycbv is None and not s.symmetric for s in specs)
    # no mass given: volume (positions merged, so the box is watertight) x 500 kg/m^3
    assert specs[0].mass == pytest.approx(0.05 * 0.05 * 0.06 * 500.0)   # "002_a" is k = 1
    assert isinstance(load_mesh(specs[0]).visual, trimesh.visual.TextureVisuals)


# ----------------------------------------------------------------------------- mesh folders


def test_ply_folder_in_mm_gets_scale_and_volume_mass(tmp_path, cache_dir):
    folder = tmp_path / "plys"
    folder.mkdir()
    trimesh.creation.box((40, 60, 80)).export(folder / "b_box.ply")
    trimesh.creation.box((20, 20, 20)).export(folder / "a_cube.ply")
    trimesh.creation.box((20, 20, 20)).export(folder / "a_cube_collision.stl")
    specs = load_objects(folder, units="mm", cache_dir=cache_dir, vhacd_resolution=LOW_RES,
                         density=1000.0)
    assert [(s.obj_id, s.name) for s in specs] == [(1, "a_cube"), (2, "b_box")]
    assert all(s.scale == 0.001 for s in specs)
    assert specs[0].collision_path.read_text().count("o ") >= 1
    assert np.allclose(load_mesh(specs[1]).extents, [0.04, 0.06, 0.08])
    assert specs[1].mass == pytest.approx(0.04 * 0.06 * 0.08 * 1000.0)
    assert object_diameter(specs[1]) == pytest.approx(np.sqrt(0.04**2 + 0.06**2 + 0.08**2))


def test_vhacd_result_is_cached(tmp_path, monkeypatch):
    import pybullet
    calls = []
    real = pybullet.vhacd

    def counting(*args, **kwargs):
        calls.append(args[0])
        return real(*args, **kwargs)

    monkeypatch.setattr(pybullet, "vhacd", counting)
    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.box((0.05, 0.03, 0.02)).export(folder / "brick.obj")
    cache = tmp_path / "cache"
    first = load_objects(folder, cache_dir=cache, vhacd_resolution=LOW_RES)
    assert len(calls) == 1
    out = first[0].collision_path
    assert out.is_file() and out.parent == cache / "vhacd" and _parts(out) >= 1
    second = load_objects(folder, cache_dir=cache, vhacd_resolution=LOW_RES)
    assert len(calls) == 1 and second[0].collision_path == out
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temp left
    c = pybullet.connect(pybullet.DIRECT)
    try:
        shape = pybullet.createCollisionShape(pybullet.GEOM_MESH, fileName=str(out),
                                              physicsClientId=c)
        assert shape >= 0
    finally:
        pybullet.disconnect(c)


# ----------------------------------------------------------------------------- sources


def test_default_source_and_cache_dir(monkeypatch, tmp_path, cache_dir):
    monkeypatch.setenv("REDE_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("REDE_CACHE_DIR")
    assert default_cache_dir() == Path.home() / ".cache" / "rede-sim"
    monkeypatch.delenv("REDE_YCB_DIR", raising=False)
    assert load_objects(cache_dir=cache_dir)[0].name == "box_tall"        # procedural
    root = _fake_ycb(tmp_path / "ycb")
    monkeypatch.setenv("REDE_YCB_DIR", str(root))
    assert [s.name for s in load_objects(cache_dir=cache_dir)] == [
        "002_master_chef_can", "003_cracker_box"]


def test_select_objects_by_name_id_and_short_name(tmp_path, cache_dir):
    specs = load_objects(_fake_ycb(tmp_path / "ycb"), cache_dir=cache_dir)
    assert [s.obj_id for s in select_objects(specs, ["003_cracker_box", 1])] == [2, 1]
    assert select_objects(specs, ["2", "cracker_box"]) == [specs[1]]
    with pytest.raises(ObjectSetError, match="banana"):
        select_objects(specs, ["banana"])


# ----------------------------------------------------------------------------- errors


def test_missing_and_empty_folders(tmp_path):
    _error(tmp_path / "nope", load_objects, tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("no meshes here")
    _error(tmp_path / "empty", load_objects, tmp_path / "empty")


def test_unknown_units(tmp_path):
    msg = _error(tmp_path, load_objects, tmp_path, units="inch")
    assert "inch" in msg


def test_ycb_object_without_mesh(tmp_path, cache_dir):
    root = _fake_ycb(tmp_path / "ycb")
    (root / "003_cracker_box" / "google_16k" / "textured.obj").unlink()
    _error(root / "003_cracker_box" / "google_16k" / "textured.obj", load_objects, root,
           cache_dir=cache_dir)
    # listed in objects.json, folder absent
    shutil.rmtree(root / "003_cracker_box")
    (root / "objects.json").write_text(json.dumps({"002_master_chef_can": {},
                                                   "004_sugar_box": {}}))
    _error(root / "004_sugar_box", load_objects, root, cache_dir=cache_dir)


def test_ycb_textured_mesh_without_texture(tmp_path, cache_dir):
    root = _fake_ycb(tmp_path / "ycb", texture=False)
    _error(root / "002_master_chef_can" / "google_16k" / "texture_map.png", load_objects, root,
           cache_dir=cache_dir)


def test_obj_with_missing_mtl_or_texture(tmp_path, cache_dir):
    folder = tmp_path / "objs"
    folder.mkdir()
    box = trimesh.creation.box((0.03, 0.03, 0.03))
    body = "\n".join(f"v {x} {y} {z}" for x, y, z in box.vertices) + "\n" + "\n".join(
        f"f {a} {b} {c}" for a, b, c in box.faces + 1)
    (folder / "cube.obj").write_text("mtllib cube.mtl\n" + body)
    _error(folder / "cube.mtl", load_objects, folder, cache_dir=cache_dir)
    (folder / "cube.mtl").write_text("newmtl m\nmap_Kd -s 1 1 1 cube.jpg\n")
    _error(folder / "cube.jpg", load_objects, folder, cache_dir=cache_dir)


@pytest.mark.parametrize("content, what", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "mapping"),
    ('{"002_master_chef_can": {"ycbv_obj_id": "one"}}', "ycbv_obj_id"),
    ('{"002_master_chef_can": {"T_g16k_to_ycbv": [1, 0, 0]}}', "T_g16k_to_ycbv"),
    ('{"002_master_chef_can": {"mass_kg": -1}}', "mass_kg"),
])
def test_malformed_objects_json(tmp_path, cache_dir, content, what):
    root = _fake_ycb(tmp_path / "ycb", names=("002_master_chef_can",))
    (root / "objects.json").write_text(content)
    msg = _error(root / "objects.json", load_objects, root, cache_dir=cache_dir)
    assert what in msg


def test_duplicate_ids(tmp_path, cache_dir):
    root = _fake_ycb(tmp_path / "ycb")
    (root / "objects.json").write_text(json.dumps({
        "002_master_chef_can": {"ycbv_obj_id": 5}, "003_cracker_box": {"ycbv_obj_id": 5}}))
    msg = _error(root, load_objects, root, cache_dir=cache_dir)
    assert "duplicate object id 5" in msg


def test_objects_json_must_list_every_folder(tmp_path, cache_dir):
    root = _fake_ycb(tmp_path / "ycb")
    (root / "objects.json").write_text(json.dumps({"002_master_chef_can": {}}))
    msg = _error(root / "objects.json", load_objects, root, cache_dir=cache_dir)
    assert "003_cracker_box" in msg


def test_spec_is_hashable_and_frozen():
    spec = ObjectSpec("a", 1, Path("a.obj"), Path("a_c.obj"))
    assert hash(spec) == hash(ObjectSpec("a", 1, Path("a.obj"), Path("a_c.obj")))
    with pytest.raises(AttributeError):
        spec.obj_id = 2
