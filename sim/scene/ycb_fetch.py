"""Download the 21 YCB-Video object models from the YCB site, in the official layout.

Each object is one archive, ``<base_url>/data/google/<id>_google_16k.tgz``, holding
``<id>/google_16k/{textured.obj, textured.mtl, texture_map.png, ...}``. :func:`fetch_ycb`
downloads the missing ones (:func:`download`: a byte progress bar, retries with exponential
back-off on network errors and 5xx answers, an interrupted file resumed with an HTTP Range
request from ``<out>/.partial/``), checks the archive's SHA-256 against the table shipped with
this package (``sim/scene/ycb_archives.json``; a mismatch is refused with one line naming the file;
an object without a digest on record gets its digest logged, to be added to the table),
extracts it safely (no absolute paths, no ``..``, no links; tarfile's ``filter="data"`` where
the Python has it) into a temporary folder inside the output folder, checks the expected
files and renames the object folder into place, so an interrupted or failed download never
leaves a half object behind. It then writes ``objects.json`` (mass,
YCB-Video id, ADD-S symmetry, ``T_g16k_to_ycbv``) from the table shipped with this package
(``rede/core/ycbv_objects.json``, :mod:`rede.core.ycb`), so :func:`sim.scene.objects.load_objects` reads the folder directly.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tarfile
import tempfile
import time
import urllib.error
import urllib.request
from functools import lru_cache
from importlib import resources
from pathlib import Path, PurePosixPath

from rede.core.atomic import atomic_write_text
from rede.core.errors import UserError
from rede.core.ycb import ycbv_objects, ycbv_table
from sim.scene.objects import (
    ObjectSetError,
    default_cache_dir,
    obj_material_files,
)

log = logging.getLogger(__name__)

YCB_BASE_URL = "http://ycb-benchmarks.s3-website-us-east-1.amazonaws.com"
CHUNK = 1 << 20
TIMEOUT_S = 60.0
RETRIES = 4                 # attempts after the first, on network errors and 5xx / 429
BACKOFF_S = 2.0             # first wait; doubled after each failed attempt


class FetchError(UserError):
    """A download or archive failed; the message names the URL or file."""


@lru_cache(maxsize=1)
def archive_digests() -> dict[str, str]:
    """{YCB id: SHA-256 hex digest of its google_16k archive} for the archives on record
    (``sim/scene/ycb_archives.json``; objects without one are checked by size only)."""
    text = resources.files("sim.scene").joinpath("ycb_archives.json").read_text()
    table = json.loads(text)
    return {k: v["sha256"] for k, v in table.get("archives", {}).items() if v.get("sha256")}


def file_sha256(path: Path) -> str:
    """SHA-256 hex digest of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


YCBV_OBJECTS: tuple[str, ...] = ycbv_objects()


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
              progress: bool = True, retries: int = RETRIES, backoff: float = BACKOFF_S,
              digests: dict[str, str] | None = None) -> Path:
    """Download the YCB-Video objects (all 21 by default) into ``out_dir``; returns it.

    ``out_dir`` defaults to ``<cache>/ycb``. Objects already complete are skipped unless
    ``force``. Writes ``out_dir/objects.json`` for every complete object there.
    ``digests``: {YCB id: SHA-256} to check the archives against (default: the package's
    table, :func:`archive_digests`).  Raises :class:`FetchError` naming the URL on network,
    HTTP or archive errors, and the file on a digest mismatch.
    """
    out_dir = Path(out_dir) if out_dir is not None else default_cache_dir() / "ycb"
    ids = resolve_ycb_ids(objects)
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        for obj in ids:
            if not force and is_complete(out_dir / obj):
                log.info("%s: already complete in %s", obj, out_dir)
                continue
            _fetch_one(obj, object_url(obj, base_url), out_dir, progress, retries, backoff,
                       (archive_digests() if digests is None else digests).get(obj))
    finally:
        write_objects_json(out_dir)
    return out_dir


def write_objects_json(out_dir: Path) -> Path:
    """Write ``out_dir/objects.json`` for the complete YCB-Video objects found there."""
    table = ycbv_table()
    present = {k: table[k] for k in YCBV_OBJECTS if is_complete(Path(out_dir) / k)}
    path = Path(out_dir) / "objects.json"
    if present or path.exists():
        atomic_write_text(path, json.dumps(present, indent=1) + "\n")
    return path


def partial_dir(out_dir: Path) -> Path:
    """Where interrupted downloads wait to be resumed: ``<out_dir>/.partial``."""
    return Path(out_dir) / ".partial"


def _fetch_one(obj: str, url: str, out_dir: Path, progress: bool, retries: int = RETRIES,
               backoff: float = BACKOFF_S, sha256: str | None = None) -> None:
    pending = partial_dir(out_dir)
    pending.mkdir(exist_ok=True)
    archive = pending / f"{obj}_google_16k.tgz"
    work = Path(tempfile.mkdtemp(dir=out_dir, prefix=f".fetch-{obj}-"))
    try:
        download(url, archive, progress=progress, desc=obj, sha256=sha256, retries=retries,
                 backoff=backoff)
        try:
            if sha256 is None:
                log.warning("%s: no SHA-256 on record for %s; it hashed to %s (add it to "
                            "sim/scene/ycb_archives.json)", obj, url, file_sha256(archive))
            extracted = work / "extracted"
            safe_extract(archive, extracted, source=url)
            src = extracted / obj
            if not is_complete(src):
                raise FetchError(f"archive {url} lacks {obj}/google_16k/textured.obj with its "
                                 f"material and texture")
            dst = out_dir / obj
            if dst.exists():                           # force: swap the old one out
                os.rename(dst, work / "old")
            os.rename(src, dst)
        finally:                       # a whole archive is not kept; only a .part resumes
            archive.unlink(missing_ok=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if pending.is_dir() and not any(pending.iterdir()):
            pending.rmdir()


class _Retry(Exception):
    """A failure worth another attempt (network, 5xx, 429, a cut-off transfer)."""


def _attempt(url: str, part: Path, progress: bool, desc: str) -> None:
    """One request for ``url``, appended to ``part`` from its current size (HTTP Range)."""
    from rede.core.logs import progress_bar
    have = part.stat().st_size if part.exists() else 0
    req = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        resp = urllib.request.urlopen(req, timeout=TIMEOUT_S)
    except urllib.error.HTTPError as e:
        if e.code == 416 and have:            # nothing left to send: the part is whole
            return
        if e.code >= 500 or e.code == 429:
            raise _Retry(f"HTTP {e.code} {e.reason}") from None
        raise FetchError(f"download failed: {url}: HTTP {e.code} {e.reason}") from None
    except (urllib.error.URLError, TimeoutError, ConnectionError, OSError) as e:
        raise _Retry(str(getattr(e, "reason", e))) from None
    with resp:
        resumed = have and resp.status == 206
        if not resumed:
            have = 0                           # the server sent the whole file
        length = resp.headers.get("Content-Length")
        length = int(length) if length and length.isdigit() else None
        total = None if length is None else have + length
        got = 0
        with open(part, "ab" if resumed else "wb") as f, \
                progress_bar(total=total, initial=have, unit="B", unit_scale=True,
                             unit_divisor=1024, desc=desc, enabled=progress, leave=False) as bar:
            try:
                for chunk in iter(lambda: resp.read(CHUNK), b""):
                    f.write(chunk)
                    got += len(chunk)
                    bar.update(len(chunk))
            except (TimeoutError, ConnectionError, OSError) as e:
                raise _Retry(f"transfer interrupted after {have + got} bytes ({e})") from None
        if length is not None and got != length:
            raise _Retry(f"transfer cut off: {have + got} of {total} bytes")


def download(url: str, dest: Path, progress: bool = True, desc: str | None = None,
             sha256: str | None = None, retries: int = RETRIES,
             backoff: float = BACKOFF_S) -> Path:
    """Download ``url`` to ``dest`` through ``dest.part``, which survives a failure so that
    the next call resumes it (HTTP Range); up to ``retries`` more attempts after network
    errors, 5xx / 429 answers or a cut-off transfer, ``backoff`` seconds first, doubling.  With
    ``sha256``, a file whose digest differs is deleted and refused (:class:`FetchError`, one
    line naming the file).  Other HTTP errors (404 ...) fail at once."""
    dest = Path(dest)
    part = dest.with_name(dest.name + ".part")
    wait, last = float(backoff), None
    for attempt in range(int(retries) + 1):
        try:
            _attempt(url, part, progress, desc or dest.name)
            break
        except _Retry as e:
            last = e
            if attempt < retries:
                log.warning("download of %s failed (%s); retrying in %.1f s", url, e, wait)
                time.sleep(wait)
                wait *= 2
    else:
        raise FetchError(f"download failed: {url}: {last} (after {int(retries) + 1} "
                         f"attempts; run again to resume)")
    if sha256 is not None:
        got = file_sha256(part)
        if got != sha256.lower():
            part.unlink(missing_ok=True)
            raise FetchError(f"{dest.name}: SHA-256 mismatch (expected {sha256}, got {got}); "
                             f"the download from {url} was refused")
    os.replace(part, dest)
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
            try:
                tar.extractall(dest, members=members, filter="data")
            except TypeError:                   # Python without extraction filters: the
                tar.extractall(dest, members=members)   # member check above is the guard
    except tarfile.TarError as e:
        raise FetchError(f"not a valid tar archive: {where} ({e})") from None
