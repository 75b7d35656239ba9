"""Download the 21 YCB-Video object models from the YCB site, in the official layout.

Each object is one archive, ``<base_url>/data/google/<id>_google_16k.tgz``, holding
``<id>/google_16k/{textured.obj, textured.mtl, texture_map.png, ...}``. :func:`fetch_ycb`
downloads the missing ones to a temporary file (with a byte progress bar), extracts it safely
(no absolute paths, no ``..``, no links) into a temporary folder inside the output folder,
checks the expected files and renames the object folder into place, so an interrupted or
failed download never leaves a half object behind. It then writes ``objects.json`` (mass,
YCB-Video id, ADD-S symmetry, ``T_g16k_to_ycbv``) from the table shipped with this package
(``sim/ycbv_objects.json``), so :func:`sim.objects.load_objects` reads the folder directly.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import tarfile
import tempfile
import urllib.error
import urllib.request
from functools import lru_cache
from importlib import resources
from pathlib import Path, PurePosixPath

from sim.errors import UserError
from sim.objects import ObjectSetError, default_cache_dir, obj_material_files, write_text_atomic

log = logging.getLogger(__name__)

YCB_BASE_URL = "http://ycb-benchmarks.s3-website-us-east-1.amazonaws.com"
CHUNK = 1 << 20
TIMEOUT_S = 60.0


class FetchError(UserError):
    """A download or archive failed; the message names the URL or file."""


@lru_cache(maxsize=1)
def ycbv_table() -> dict[str, dict]:
    """Per YCB id (``"002_master_chef_can"``...): name, ycbv_obj_id, mass_kg,
    symmetric_for_adds, T_g16k_to_ycbv (16 floats, row-major, metres)."""
    text = resources.files("sim").joinpath("ycbv_objects.json").read_text()
    return json.loads(text)


YCBV_OBJECTS: tuple[str, ...] = tuple(sorted(ycbv_table(), key=lambda k: ycbv_table()[k]
                                             ["ycbv_obj_id"]))


def object_url(obj: str, base_url: str = YCB_BASE_URL) -> str:
    """The archive URL of YCB object ``obj`` (``"002_master_chef_can"``)."""
    return f"{base_url.rstrip('/')}/data/google/{obj}_google_16k.tgz"


def resolve_ycb_ids(objects: list[str | int] | None) -> list[str]:
    """YCB ids for ``objects`` given as ids, short names or YCB-Video numbers (None: all)."""
    if objects is None:
        return list(YCBV_OBJECTS)
    table = ycbv_table()
    by_short = {v["name"]: k for k, v in table.items()}
    by_num = {v["ycbv_obj_id"]: k for k, v in table.items()}
    out = []
    for o in objects:
        key = str(o).strip()
        obj = key if key in table else by_short.get(key) or (
            by_num.get(int(key)) if key.isdigit() else None)
        if obj is None:
            raise FetchError(f"unknown YCB-Video object {o!r}; known: {', '.join(YCBV_OBJECTS)}")
        if obj not in out:
            out.append(obj)
    return out


def is_complete(obj_dir: Path) -> bool:
    """Whether ``<obj_dir>/google_16k`` holds textured.obj, its MTL and its texture."""
    mesh = Path(obj_dir) / "google_16k" / "textured.obj"
    if not mesh.is_file():
        return False
    try:
        files = obj_material_files(mesh)
    except ObjectSetError:
        return False
    return any(f.suffix.lower() == ".mtl" for f in files) and \
        any(f.suffix.lower() != ".mtl" for f in files)


def fetch_ycb(out_dir: Path | None = None, objects: list[str | int] | None = None,
              base_url: str = YCB_BASE_URL, force: bool = False,
              progress: bool = True) -> Path:
    """Download the YCB-Video objects (all 21 by default) into ``out_dir``; returns it.

    ``out_dir`` defaults to ``<cache>/ycb``. Objects already complete are skipped unless
    ``force``. Writes ``out_dir/objects.json`` for every complete object there.
    Raises :class:`FetchError` naming the URL on network, HTTP or archive errors.
    """
    out_dir = Path(out_dir) if out_dir is not None else default_cache_dir() / "ycb"
    ids = resolve_ycb_ids(objects)
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        for obj in ids:
            if not force and is_complete(out_dir / obj):
                log.info("%s: already complete in %s", obj, out_dir)
                continue
            _fetch_one(obj, object_url(obj, base_url), out_dir, progress)
    finally:
        write_objects_json(out_dir)
    return out_dir


def write_objects_json(out_dir: Path) -> Path:
    """Write ``out_dir/objects.json`` for the complete YCB-Video objects found there."""
    table = ycbv_table()
    present = {k: table[k] for k in YCBV_OBJECTS if is_complete(Path(out_dir) / k)}
    path = Path(out_dir) / "objects.json"
    if present or path.exists():
        write_text_atomic(path, json.dumps(present, indent=1) + "\n")
    return path


def _fetch_one(obj: str, url: str, out_dir: Path, progress: bool) -> None:
    work = Path(tempfile.mkdtemp(dir=out_dir, prefix=f".fetch-{obj}-"))
    try:
        archive = work / "archive.tgz"
        download(url, archive, progress=progress, desc=obj)
        extracted = work / "extracted"
        safe_extract(archive, extracted, source=url)
        src = extracted / obj
        if not is_complete(src):
            raise FetchError(f"archive {url} lacks {obj}/google_16k/textured.obj with its "
                             f"material and texture")
        dst = out_dir / obj
        if dst.exists():                               # force: swap the old one out
            os.rename(dst, work / "old")
        os.rename(src, dst)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def download(url: str, dest: Path, progress: bool = True, desc: str | None = None) -> Path:
    """Download ``url`` to ``dest`` (written as a temporary file, then renamed)."""
    from tqdm import tqdm
    dest = Path(dest)
    tmp = dest.with_name(dest.name + ".part")
    try:
        with urllib.request.urlopen(url, timeout=TIMEOUT_S) as resp, open(tmp, "wb") as f:
            total = resp.headers.get("Content-Length")
            total = int(total) if total and total.isdigit() else None
            got = 0
            with tqdm(total=total, unit="B", unit_scale=True, unit_divisor=1024,
                      desc=desc or dest.name, disable=not progress, leave=False) as bar:
                for chunk in iter(lambda: resp.read(CHUNK), b""):
                    f.write(chunk)
                    got += len(chunk)
                    bar.update(len(chunk))
        if total is not None and got != total:
            raise FetchError(f"download of {url} truncated: {got} of {total} bytes")
        os.replace(tmp, dest)
    except urllib.error.HTTPError as e:
        raise FetchError(f"download failed: {url}: HTTP {e.code} {e.reason}") from None
    except urllib.error.URLError as e:
        raise FetchError(f"download failed: {url}: {e.reason}") from None
    except (TimeoutError, ConnectionError) as e:
        raise FetchError(f"download failed: {url}: {e}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return dest


def safe_extract(archive: Path, dest: Path, source: str | None = None) -> None:
    """Extract a tar archive into ``dest``, refusing absolute paths, ``..`` and non-files."""
    where = source or str(archive)
    try:
        with tarfile.open(archive, "r:*") as tar:
            members = tar.getmembers()
            for m in members:
                p = PurePosixPath(m.name)
                if p.is_absolute() or ".." in p.parts or m.name.startswith(("/", "\\")):
                    raise FetchError(f"unsafe path {m.name!r} in archive {where}")
                if not (m.isfile() or m.isdir()):
                    raise FetchError(f"archive {where} holds a link or special file: {m.name!r}")
            dest.mkdir(parents=True, exist_ok=True)
            tar.extractall(dest, members=members, filter="data")
    except tarfile.TarError as e:
        raise FetchError(f"not a valid tar archive: {where} ({e})") from None
