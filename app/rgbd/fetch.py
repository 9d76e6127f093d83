"""Download and unpack TUM RGB-D sequences (pure urllib): resumable, size/checksum checked, atomic unpack.

- The archive downloads into ``<dest>/<name>.tgz.part``; a second run resumes with an HTTP Range
  request (a server answering 200 instead of 206 restarts the file).
- The size is checked against Content-Length / Content-Range; a SHA-256 is checked when given
  (``--sha256``) or known in :data:`KNOWN_SHA256` (empty: the benchmark publishes no checksums).
- The archive is unpacked into a hidden temporary sibling folder and renamed into place, so
  ``<dest>/<name>`` is either complete or absent. Members with absolute paths, ``..``, links or
  device files are refused before anything is written.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import tarfile
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path, PurePosixPath

from app.core.errors import DataError, SlamlabError

DEFAULT_BASE_URL = "https://cvg.cit.tum.de/rgbd/dataset"  # e.g. .../freiburg2/rgbd_dataset_freiburg2_desk.tgz
KNOWN_SHA256: dict[str, str] = {}  # name -> hex digest; none published by the benchmark
CHUNK_BYTES = 1 << 20
TIMEOUT_S = 60.0


class FetchError(SlamlabError):
    """Network or server problem during a download."""


def sequence_name(sequence: str) -> tuple[str, str]:
    """'fr2/desk' | 'fr2_desk' | 'freiburg2_desk' | 'rgbd_dataset_freiburg2_desk' -> (category, full name)."""
    s = sequence.strip().lower().removeprefix("rgbd_dataset_").replace("/", "_")
    m = re.fullmatch(r"(?:freiburg|fr)([123])_([a-z0-9_]+)", s)
    if m is None:
        raise SlamlabError(f"sequence {sequence!r}: expected e.g. 'freiburg2_desk' or 'fr2/desk'")
    category = f"freiburg{m.group(1)}"
    return category, f"rgbd_dataset_{category}_{m.group(2)}"


def sequence_url(sequence: str, base_url: str = DEFAULT_BASE_URL) -> str:
    category, name = sequence_name(sequence)
    return f"{base_url.rstrip('/')}/{category}/{name}.tgz"


def download(url: str, part: Path, on_bytes: Callable[[int, int | None], None] | None = None) -> int:
    """Download ``url`` into ``part`` (resuming a partial file); returns the total size in bytes."""
    have = part.stat().st_size if part.exists() else 0
    req = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        resp = urllib.request.urlopen(req, timeout=TIMEOUT_S)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:  # our partial file is not a prefix the server knows: restart
            part.unlink()
            return download(url, part, on_bytes)
        raise FetchError(f"{url}: HTTP {exc.code} {exc.reason}") from None
    except (urllib.error.URLError, OSError) as exc:
        raise FetchError(f"{url}: {getattr(exc, 'reason', exc)} (the download needs a network connection to that "
                         "server; a sequence already unpacked under --dest is used without one)") from None
    with resp:
        if resp.status == 206:
            m = re.match(r"bytes (\d+)-\d+/(\d+|\*)", resp.headers.get("Content-Range", ""))
            if m is None or int(m.group(1)) != have:
                raise FetchError(f"{url}: bad Content-Range {resp.headers.get('Content-Range')!r}")
            total = int(m.group(2)) if m.group(2) != "*" else None
            mode = "ab"
        else:
            have = 0
            cl = resp.headers.get("Content-Length")
            total = int(cl) if cl is not None else None
            mode = "wb"
        done = have
        try:
            with open(part, mode) as f:
                while True:
                    chunk = resp.read(CHUNK_BYTES)
                    if not chunk:
                        break
                    f.write(chunk)
                    done += len(chunk)
                    if on_bytes is not None:
                        on_bytes(done, total)
        except (OSError, urllib.error.URLError) as exc:
            raise FetchError(f"{url}: connection lost after {done} bytes ({exc}); run again to resume") from None
    if total is not None and done != total:
        raise FetchError(f"{url}: incomplete download ({done} of {total} bytes); run again to resume")
    return done


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK_BYTES), b""):
            h.update(block)
    return h.hexdigest()


def _check_members(tar: tarfile.TarFile, archive: Path) -> None:
    for m in tar.getmembers():
        p = PurePosixPath(m.name)
        if p.is_absolute() or ".." in p.parts or m.name.startswith(("/", "\\")):
            raise DataError(archive, f"refusing member {m.name!r}: path escapes the destination")
        if m.issym() or m.islnk() or m.isdev() or m.isfifo():
            raise DataError(archive, f"refusing member {m.name!r}: links and device files are not allowed")


def unpack_atomic(archive: Path, dest: Path, name: str) -> Path:
    """Extract ``archive`` so that ``dest/name`` appears complete or not at all."""
    final = dest / name
    tmp = dest / f".{name}.unpack-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        try:
            with tarfile.open(archive, "r:*") as tar:
                _check_members(tar, archive)
                tar.extractall(tmp, filter="data")
        except (tarfile.TarError, EOFError, OSError) as exc:
            raise DataError(archive, f"cannot unpack: {exc}") from None
        entries = list(tmp.iterdir())
        src = entries[0] if len(entries) == 1 and entries[0].is_dir() else tmp
        if src is tmp:  # archive without a single top-level folder: the temp folder itself is the sequence
            os.rename(tmp, final)
        else:
            os.rename(src, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return final


def fetch_tum(sequence: str, dest: Path, base_url: str = DEFAULT_BASE_URL, sha256: str | None = None,
              keep_archive: bool = False, on_bytes: Callable[[int, int | None], None] | None = None,
              log: Callable[[str], None] | None = None) -> Path:
    """Download + verify + unpack one sequence into ``dest/rgbd_dataset_<sequence>``; returns that path."""
    _category, name = sequence_name(sequence)
    dest = Path(dest)
    final = dest / name
    if final.exists():
        if log:
            log(f"{final} already exists; nothing to do")
        return final
    made = [q for q in (dest, *dest.parents) if not q.exists()]  # the folders this call creates
    dest.mkdir(parents=True, exist_ok=True)
    try:
        return _fetch_into(sequence, name, dest, final, base_url, sha256, keep_archive, on_bytes, log)
    except BaseException:
        for q in made:  # a failed fetch leaves no empty folder behind (a partial download is kept: it resumes)
            if q.is_dir() and not any(q.iterdir()):
                q.rmdir()
        raise


def _fetch_into(sequence: str, name: str, dest: Path, final: Path, base_url: str, sha256: str | None,
                keep_archive: bool, on_bytes: Callable[[int, int | None], None] | None,
                log: Callable[[str], None] | None) -> Path:
    url = sequence_url(sequence, base_url)
    part = dest / f"{name}.tgz.part"
    archive = dest / f"{name}.tgz"
    if not archive.exists():
        if log:
            log(f"downloading {url}" + (f" (resuming at {part.stat().st_size} bytes)" if part.exists() else ""))
        download(url, part, on_bytes)
        expected = (sha256 or KNOWN_SHA256.get(name) or "").lower()
        if expected:
            got = sha256_of(part)
            if got != expected:
                part.unlink()
                raise DataError(part, f"SHA-256 mismatch: expected {expected}, got {got}; the download was "
                                "removed")
        os.replace(part, archive)
    elif sha256:
        got = sha256_of(archive)
        if got != sha256.lower():
            raise DataError(archive, f"SHA-256 mismatch: expected {sha256.lower()}, got {got}")
    out = unpack_atomic(archive, dest, name)
    if not keep_archive:
        archive.unlink()
    if log:
        log(f"unpacked into {out}")
    return out
