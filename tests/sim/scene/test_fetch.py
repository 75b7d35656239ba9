import functools
import io
import json
import tarfile
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
import trimesh

from rede.core.errors import UserError
from rede.core.ycb import ycbv_table
from sim.scene.objects import load_mesh, load_objects
from sim.scene.ycb_fetch import (
    YCBV_OBJECTS,
    FetchError,
    fetch_ycb,
    object_url,
    resolve_ycb_ids,
)

OBJS = ("002_master_chef_can", "024_bowl")


def _obj_files(k: int) -> dict[str, bytes]:
    """A tiny textured mesh as the files of a google_16k folder."""
    from PIL import Image
    box = trimesh.creation.box((0.03 + 0.01 * k, 0.04, 0.05))
    lines = ["mtllib textured.mtl", "usemtl material_0"]
    lines += [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines += [f"vt {u} {v}" for u, v in np.random.default_rng(k).random((8, 2))]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in box.faces + 1]
    png = io.BytesIO()
    Image.fromarray(np.full((4, 4, 3), 60 * k, np.uint8)).save(png, format="PNG")
    stl = io.BytesIO()
    box.export(stl, file_type="stl")
    return {"textured.obj": ("\n".join(lines) + "\n").encode(),
            "textured.mtl": b"newmtl material_0\nmap_Kd texture_map.png\n",
            "texture_map.png": png.getvalue(), "textured_vhacd.stl": stl.getvalue()}


def _tgz(path: Path, members: dict[str, bytes]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(path, "w:gz") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.fixture()
def server(tmp_path):
    """An HTTP server on 127.0.0.1 serving the YCB site's layout for two objects."""
    root = tmp_path / "site"
    for k, obj in enumerate(OBJS):
        _tgz(root / "data" / "google" / f"{obj}_google_16k.tgz",
             {f"{obj}/google_16k/{name}": data for name, data in _obj_files(k).items()})
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(root)))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}", root
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(5)


def _visible(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_table_matches_the_ycbv_objects():
    table = ycbv_table()
    assert len(YCBV_OBJECTS) == 21
    assert [table[o]["ycbv_obj_id"] for o in YCBV_OBJECTS] == list(range(1, 22))
    assert all(len(table[o]["T_g16k_to_ycbv"]) == 16 for o in YCBV_OBJECTS)
    assert resolve_ycb_ids(["bowl", 1, "024_bowl", "21"]) == [
        "024_bowl", "002_master_chef_can", "061_foam_brick"]
    with pytest.raises(FetchError, match="banana_split"):
        resolve_ycb_ids(["banana_split"])
    assert object_url("024_bowl", "http://h/") == "http://h/data/google/024_bowl_google_16k.tgz"


def test_shared_models_folder_has_the_same_ids(ycb_dir):
    assert tuple(sorted(p.name for p in ycb_dir.iterdir() if p.is_dir())) == YCBV_OBJECTS
    shared = json.loads((ycb_dir / "objects.json").read_text())
    assert shared == ycbv_table()


def test_fetch_layout_objects_json_and_load(server, tmp_path, cache_dir):
    url, _ = server
    out = fetch_ycb(tmp_path / "ycb", objects=list(OBJS), base_url=url, progress=False)
    assert _visible(out) == sorted([*OBJS, "objects.json"])
    for obj in OBJS:
        assert (out / obj / "google_16k" / "textured.obj").is_file()
        assert (out / obj / "google_16k" / "texture_map.png").is_file()
    meta = json.loads((out / "objects.json").read_text())
    assert sorted(meta) == sorted(OBJS)
    assert meta["024_bowl"] == ycbv_table()["024_bowl"]
    specs = load_objects(out, cache_dir=cache_dir)
    assert [(s.obj_id, s.name, s.symmetric) for s in specs] == [
        (1, "002_master_chef_can", False), (13, "024_bowl", True)]
    assert specs[1].transform_to_ycbv() is not None
    assert isinstance(load_mesh(specs[0]).visual, trimesh.visual.TextureVisuals)


def test_complete_objects_are_skipped_unless_forced(server, tmp_path):
    url, root = server
    out = fetch_ycb(tmp_path / "ycb", objects=["002_master_chef_can"], base_url=url,
                    progress=False)
    mesh = out / "002_master_chef_can" / "google_16k" / "textured.obj"
    mesh.write_text(mesh.read_text() + "# local edit\n")
    (root / "data" / "google" / "002_master_chef_can_google_16k.tgz").unlink()  # offline now
    fetch_ycb(out, objects=list(OBJS), base_url=url, progress=False)         # skip + fetch
    assert mesh.read_text().endswith("# local edit\n")
    assert sorted(json.loads((out / "objects.json").read_text())) == sorted(OBJS)
    fetch_ycb(out, objects=["024_bowl"], base_url=url, progress=False, force=True)
    with pytest.raises(FetchError):                                          # archive gone
        fetch_ycb(out, objects=["002_master_chef_can"], base_url=url, progress=False,
                  force=True)
    assert mesh.read_text().endswith("# local edit\n")    # a failed re-fetch keeps the old one


def test_http_404_is_a_clear_error_and_leaves_nothing(server, tmp_path):
    url, _ = server
    out = tmp_path / "ycb"
    with pytest.raises(FetchError) as info:
        fetch_ycb(out, objects=["003_cracker_box"], base_url=url, progress=False)
    assert isinstance(info.value, UserError)
    assert object_url("003_cracker_box", url) in str(info.value) and "404" in str(info.value)
    assert _visible(out) == []


def test_unreachable_host_names_the_url(tmp_path):
    with pytest.raises(FetchError, match=r"http://127\.0\.0\.1:9/data/google/024_bowl"):
        fetch_ycb(tmp_path / "ycb", objects=["024_bowl"], base_url="http://127.0.0.1:9",
                  progress=False, retries=1, backoff=0.01)


@pytest.mark.parametrize("evil", ["../evil.txt", "/tmp/evil_abs.txt",
                                  "024_bowl/google_16k/../../../evil.txt"])
def test_malicious_archive_members_are_rejected(server, tmp_path, evil):
    url, root = server
    members = {f"024_bowl/google_16k/{n}": d for n, d in _obj_files(1).items()}
    members[evil] = b"owned"
    _tgz(root / "data" / "google" / "024_bowl_google_16k.tgz", members)
    out = tmp_path / "deep" / "ycb"
    with pytest.raises(FetchError, match="unsafe path"):
        fetch_ycb(out, objects=["024_bowl"], base_url=url, progress=False)
    assert _visible(out) == []
    assert not (tmp_path / "deep" / "evil.txt").exists() and not (tmp_path / "evil.txt").exists()
    assert not Path("/tmp/evil_abs.txt").exists()


def test_archive_without_the_mesh_is_rejected(server, tmp_path):
    url, root = server
    _tgz(root / "data" / "google" / "024_bowl_google_16k.tgz",
         {"024_bowl/google_16k/readme.txt": b"nothing here"})
    with pytest.raises(FetchError, match="textured.obj"):
        fetch_ycb(tmp_path / "ycb", objects=["024_bowl"], base_url=url, progress=False)
    assert _visible(tmp_path / "ycb") == []


def test_cli_fetch_and_list(server, tmp_path, capsys, cache_dir):
    import argparse

    from sim import assets_cli
    url, _ = server
    parser = argparse.ArgumentParser(prog="rede assets")
    assets_cli.add_arguments(parser)
    out = tmp_path / "ycb"
    args = parser.parse_args(["fetch-ycb", "--out", str(out), "--base-url", url, "--quiet",
                              "--objects", "bowl"])
    assert assets_cli.run(args) == 0
    assert "1/1" in capsys.readouterr().out
    assert assets_cli.run(parser.parse_args(["list", "--objects", str(out)])) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["id", "name", "mass_kg", "symmetric", "diameter_mm"]
    assert table[1].split()[:4] == ["13", "024_bowl", "0.147", "true"]
    assert assets_cli.run(parser.parse_args([])) == 2


# ----------------------------------------------------------------------- safe downloads

class _RangeFlaky(_Quiet):
    """Serves files with HTTP Range support; the first ``fail`` requests answer 503, and
    ``cut`` (bytes) stops the first full answer early (a dropped connection)."""
    fail = 0
    cut = None
    ranges: list = []

    def do_GET(self):
        cls = type(self)
        if cls.fail > 0:
            cls.fail -= 1
            self.send_error(503, "busy")
            return
        path = Path(self.translate_path(self.path))
        if not path.is_file():
            self.send_error(404, "not found")
            return
        data = path.read_bytes()
        rng = self.headers.get("Range")
        cls.ranges.append(rng)
        start = int(rng.split("=")[1].split("-")[0]) if rng else 0
        body = data[start:]
        self.send_response(206 if rng else 200)
        self.send_header("Content-Length", str(len(body)))
        if rng:
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        self.end_headers()
        if cls.cut is not None and not rng:
            self.wfile.write(body[:cls.cut])
            cls.cut = None
            self.wfile.flush()
            self.connection.close()
            return
        self.wfile.write(body)


@pytest.fixture()
def flaky(server):
    """The same site served by :class:`_RangeFlaky` (reset per test)."""
    _, root = server
    handler = type("H", (_RangeFlaky,), {"fail": 0, "cut": None, "ranges": []})
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=str(root)))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}", root, handler
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(5)


def _archive(root, obj):
    return root / "data" / "google" / f"{obj}_google_16k.tgz"


def test_retries_with_backoff_then_succeeds(flaky, tmp_path):
    url, root, handler = flaky
    handler.fail = 2
    out = fetch_ycb(tmp_path / "ycb", objects=["024_bowl"], base_url=url, progress=False,
                    backoff=0.01)
    assert (out / "024_bowl" / "google_16k" / "textured.obj").is_file()
    handler.fail = 5
    with pytest.raises(FetchError, match="HTTP 503.*after 3 attempts"):
        fetch_ycb(tmp_path / "other", objects=["024_bowl"], base_url=url, progress=False,
                  retries=2, backoff=0.01)


def test_a_cut_transfer_resumes_with_a_range_request(flaky, tmp_path):
    url, root, handler = flaky
    size = _archive(root, "024_bowl").stat().st_size
    handler.cut = size // 2
    out = fetch_ycb(tmp_path / "ycb", objects=["024_bowl"], base_url=url, progress=False,
                    backoff=0.01)
    assert (out / "024_bowl" / "google_16k" / "textured.obj").is_file()
    assert handler.ranges == [None, f"bytes={size // 2}-"]
    assert not (out / ".partial").exists()                    # nothing left behind
    # a part left by an earlier run (killed) is resumed by the next one
    from sim.scene.ycb_fetch import partial_dir
    part = partial_dir(tmp_path / "next") / "002_master_chef_can_google_16k.tgz.part"
    part.parent.mkdir(parents=True)
    data = _archive(root, "002_master_chef_can").read_bytes()
    part.write_bytes(data[:100])
    handler.ranges.clear()
    fetch_ycb(tmp_path / "next", objects=["002_master_chef_can"], base_url=url, progress=False)
    assert handler.ranges == ["bytes=100-"]
    assert (tmp_path / "next" / "002_master_chef_can" / "google_16k" / "textured.obj").is_file()


def test_sha256_mismatch_is_refused_and_a_match_passes(flaky, tmp_path, caplog):
    import hashlib
    url, root, _ = flaky
    good = hashlib.sha256(_archive(root, "024_bowl").read_bytes()).hexdigest()
    with pytest.raises(FetchError) as info:
        fetch_ycb(tmp_path / "bad", objects=["024_bowl"], base_url=url, progress=False,
                  digests={"024_bowl": "0" * 64})
    msg = str(info.value)
    assert "024_bowl_google_16k.tgz" in msg and "SHA-256 mismatch" in msg and "\n" not in msg
    assert not (tmp_path / "bad" / "024_bowl").exists()
    assert not list((tmp_path / "bad").rglob("*.part"))        # the bad file is gone
    fetch_ycb(tmp_path / "good", objects=["024_bowl"], base_url=url, progress=False,
              digests={"024_bowl": good})
    assert (tmp_path / "good" / "024_bowl" / "google_16k" / "textured.obj").is_file()
    # no digest on record: it downloads, and the log gives the digest for the table
    with caplog.at_level("WARNING"):
        fetch_ycb(tmp_path / "none", objects=["024_bowl"], base_url=url, progress=False,
                  digests={})
    assert good in caplog.text


def test_the_package_table_holds_valid_digests():
    from sim.scene.ycb_fetch import archive_digests
    for obj, digest in archive_digests().items():
        assert obj in YCBV_OBJECTS and len(digest) == 64 and int(digest, 16) >= 0


def test_extraction_without_tarfile_filters(server, tmp_path, monkeypatch):
    """Pythons whose tarfile has no ``filter=``: the member check alone guards, and still
    refuses what it must."""
    url, root = server
    real = tarfile.TarFile.extractall

    def old_extractall(self, path=".", members=None, *, numeric_owner=False, **kw):
        if "filter" in kw:
            raise TypeError("extractall() got an unexpected keyword argument 'filter'")
        return real(self, path, members, numeric_owner=numeric_owner)
    monkeypatch.setattr(tarfile.TarFile, "extractall", old_extractall)
    out = fetch_ycb(tmp_path / "ycb", objects=["024_bowl"], base_url=url, progress=False)
    assert (out / "024_bowl" / "google_16k" / "textured.obj").is_file()
    _tgz(_archive(root, "024_bowl"), {"../evil.txt": b"x"})
    with pytest.raises(FetchError, match="unsafe path"):
        fetch_ycb(tmp_path / "y2", objects=["024_bowl"], base_url=url, progress=False)
    assert not (tmp_path / "evil.txt").exists()
