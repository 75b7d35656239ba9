"""The on-disk cache of parsed meshes gives back what trimesh parsed, and never stale data."""
import os

import numpy as np
import trimesh

from sim.scene import mesh_cache
from sim.scene.objects import (
    _load_mesh_cached,
    default_cache_dir,
    load_objects,
    select_objects,
)


def _same(a, b):
    return (all(np.array_equal(getattr(a, k), getattr(b, k))
                for k in ("vertices", "faces", "vertex_normals"))
            and np.array_equal(a.visual.uv, b.visual.uv)
            and np.array_equal(np.asarray(a.visual.material.image),
                               np.asarray(b.visual.material.image))
            and np.array_equal(a.visual.material.diffuse, b.visual.material.diffuse))


def test_a_cached_ycb_mesh_equals_the_parsed_one(ycb_dir, tmp_path):
    spec = select_objects(load_objects(ycb_dir), ["025_mug"])[0]
    parsed = trimesh.load(spec.mesh_path, force="mesh")
    f = mesh_cache.cache_file(tmp_path, spec.mesh_path)
    assert mesh_cache.save(parsed, f) and f.is_file()
    back = mesh_cache.load(f)
    assert _same(parsed, back)
    assert not list(f.parent.glob(".*"))                        # no temporary left behind


def test_load_mesh_writes_and_then_reads_the_cache(ycb_dir):
    spec = select_objects(load_objects(ycb_dir), ["005_tomato_soup_can"])[0]
    f = mesh_cache.cache_file(default_cache_dir(), spec.mesh_path)
    f.unlink(missing_ok=True)
    _load_mesh_cached.cache_clear()                              # earlier tests loaded it too
    mtime = os.stat(spec.mesh_path).st_mtime_ns
    first = _load_mesh_cached(str(spec.mesh_path), mtime, 1.0)
    assert f.is_file()
    _load_mesh_cached.cache_clear()
    again = _load_mesh_cached(str(spec.mesh_path), mtime, 1.0)
    assert again is not first and _same(first, again)


def test_a_changed_file_gets_a_new_entry_and_garbage_is_ignored(tmp_path):
    path = tmp_path / "box.obj"
    trimesh.creation.box().export(path)
    f1 = mesh_cache.cache_file(tmp_path, path)
    os.utime(path, ns=(1, 1))
    assert mesh_cache.cache_file(tmp_path, path) != f1
    f1.parent.mkdir(parents=True, exist_ok=True)
    f1.write_bytes(b"not an npz")
    assert mesh_cache.load(f1) is None
    plain = trimesh.load(path, force="mesh")                    # no texture: cached too
    assert mesh_cache.save(plain, f1)
    back = mesh_cache.load(f1)
    assert np.array_equal(back.vertices, plain.vertices) and np.array_equal(back.faces, plain.faces)
