"""`slamlab data fetch tum` against a loopback HTTP server: download, resume, checksum, unsafe tars."""
from __future__ import annotations

import hashlib
import io
import tarfile
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from app.rgbd.fetch import FetchError, fetch_tum, sequence_name, sequence_url
from app.core.errors import DataError

NAME = "rgbd_dataset_freiburg2_tiny"


def _tgz(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


GOOD = _tgz({f"{NAME}/rgb.txt": b"# rgb\n0.0 rgb/0.png\n", f"{NAME}/depth.txt": b"# d\n0.0 depth/0.png\n",
             f"{NAME}/rgb/0.png": bytes(range(256)) * 64})
EVIL = _tgz({f"{NAME}/rgb.txt": b"x", "../escaped.txt": b"evil"})


@pytest.fixture
def server():
    files: dict[str, bytes] = {}
    log: list[dict] = []

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            data = files.get(self.path)
            rng = self.headers.get("Range")
            log.append({"path": self.path, "range": rng})
            if data is None:
                self.send_error(404)
                return
            start = 0
            if rng:
                start = int(rng.removeprefix("bytes=").split("-")[0])
                if start >= len(data):
                    self.send_error(416)
                    return
                self.send_response(206)
                self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
            else:
                self.send_response(200)
            self.send_header("Content-Length", str(len(data) - start))
            self.end_headers()
            self.wfile.write(data[start:])

        def log_message(self, *args):
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/rgbd/dataset", files, log
    httpd.shutdown()
    httpd.server_close()


def test_names_and_urls():
    assert sequence_name("fr2/desk") == ("freiburg2", "rgbd_dataset_freiburg2_desk")
    assert sequence_name("rgbd_dataset_freiburg1_xyz") == ("freiburg1", "rgbd_dataset_freiburg1_xyz")
    assert sequence_url("freiburg2_desk") == \
        "https://cvg.cit.tum.de/rgbd/dataset/freiburg2/rgbd_dataset_freiburg2_desk.tgz"


def test_download_and_unpack(server, tmp_path):
    base, files, log = server
    files[f"/rgbd/dataset/freiburg2/{NAME}.tgz"] = GOOD
    out = fetch_tum("fr2/tiny", tmp_path, base, sha256=hashlib.sha256(GOOD).hexdigest())
    assert out == tmp_path / NAME
    assert (out / "rgb" / "0.png").read_bytes() == bytes(range(256)) * 64
    assert sorted(p.name for p in tmp_path.iterdir()) == [NAME]  # no archive, no .part, no temp folder
    assert log[-1]["range"] is None


def test_resume_after_truncated_part(server, tmp_path):
    base, files, log = server
    files[f"/rgbd/dataset/freiburg2/{NAME}.tgz"] = GOOD
    half = len(GOOD) // 2
    (tmp_path / f"{NAME}.tgz.part").write_bytes(GOOD[:half])
    out = fetch_tum("freiburg2_tiny", tmp_path, base, sha256=hashlib.sha256(GOOD).hexdigest())
    assert log[-1]["range"] == f"bytes={half}-"
    assert (out / "rgb.txt").read_bytes().startswith(b"# rgb")


def test_checksum_mismatch_leaves_nothing(server, tmp_path):
    base, files, _log = server
    files[f"/rgbd/dataset/freiburg2/{NAME}.tgz"] = GOOD
    with pytest.raises(DataError, match="SHA-256 mismatch"):
        fetch_tum("fr2/tiny", tmp_path, base, sha256="0" * 64)
    assert list(tmp_path.iterdir()) == []


def test_refuses_escaping_members(server, tmp_path):
    base, files, _log = server
    files[f"/rgbd/dataset/freiburg2/{NAME}.tgz"] = EVIL
    with pytest.raises(DataError, match="escapes the destination"):
        fetch_tum("fr2/tiny", tmp_path / "dest", base)
    assert not (tmp_path / "escaped.txt").exists()
    assert not (tmp_path / "dest" / NAME).exists()
    assert not [p for p in (tmp_path / "dest").iterdir() if p.name.startswith(".")]  # temp folder removed


def test_http_error_is_clear(server, tmp_path):
    base, _files, _log = server
    with pytest.raises(FetchError, match="HTTP 404"):
        fetch_tum("fr3/missing", tmp_path, base)


def test_failed_fetch_leaves_no_folder_it_made(server, tmp_path):
    base, _files, _log = server
    dest = tmp_path / "data" / "tum_rgbd"
    with pytest.raises(FetchError, match="HTTP 404"):
        fetch_tum("fr3/missing", dest, base)
    assert not (tmp_path / "data").exists()  # both folders were made by the call, both are gone
    # control: a folder that was there before the call stays, empty or not
    dest.mkdir(parents=True)
    with pytest.raises(FetchError, match="HTTP 404"):
        fetch_tum("fr3/missing", dest, base)
    assert dest.is_dir()


def test_unreachable_server_says_a_network_is_needed(tmp_path):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(FetchError, match="needs a network connection"):
        fetch_tum("fr2/tiny", tmp_path / "dest", f"http://127.0.0.1:{port}/rgbd/dataset")
    assert not (tmp_path / "dest").exists()
