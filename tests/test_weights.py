"""sam6d.weights: the checkpoint table, resumable verified downloads, verify, and `sam6d weights`.

Every transfer goes to a small HTTP server on 127.0.0.1 started here; no other network is used.
"""

from __future__ import annotations

import hashlib
import http.server
import random
import re
import threading
import urllib.request

import pytest

from sam6d import weights_fetch as F
from sam6d.errors import InputError
from sam6d.weights import (
    REGISTRY,
    WeightsChecksumError,
    WeightsDownloadError,
    WeightsFile,
    WeightsMissing,
    WeightsNotDownloadable,
    verify,
    weights_dir,
    weights_path,
)
from sam6d.weights_fetch import download

PAYLOAD = random.Random(0).randbytes(300_000)
SHA = hashlib.sha256(PAYLOAD).hexdigest()
MD5 = hashlib.md5(PAYLOAD).hexdigest()


class _Handler(http.server.BaseHTTPRequestHandler):
    mode = "ok"  # ok | truncate | corrupt | ignore_range
    log: list  # (path, Range header, bytes sent) per request

    def log_message(self, *args):  # keep pytest output clean
        pass

    def do_GET(self):
        if self.path != "/ckpt.bin":
            self.send_error(404)
            return
        body, start, status = PAYLOAD, 0, 200
        rng = self.headers.get("Range")
        if rng and self.mode != "ignore_range":
            m = re.fullmatch(r"bytes=(\d+)-", rng)
            start = int(m.group(1))
            if start >= len(PAYLOAD):
                self.log.append((self.path, rng, 0))  # before replying: the client may check at once
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(PAYLOAD)}")
                self.end_headers()
                return
            body, status = PAYLOAD[start:], 206
        self.send_response(status)
        self.send_header("Content-Length", str(len(body)))
        if status == 206:
            self.send_header("Content-Range", f"bytes {start}-{len(PAYLOAD) - 1}/{len(PAYLOAD)}")
        self.end_headers()
        if self.mode == "truncate":
            body = body[: len(body) // 2]  # announce everything, send half, hang up
        elif self.mode == "corrupt":
            body = body[:1000] + bytes([body[1000] ^ 0xFF]) + body[1001:]
        self.log.append((self.path, rng, len(body)))  # before the body ends: the client may check at once
        self.wfile.write(body)


@pytest.fixture
def server():
    handler = type("Handler", (_Handler,), {"log": [], "mode": "ok"})
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    try:
        yield handler, f"http://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        httpd.server_close()


_NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))


def opener(req):
    return _NO_PROXY.open(req, timeout=10)


def reg(base, **kw):
    fields = dict(url=f"{base}/ckpt.bin", size=len(PAYLOAD), sha256=SHA)
    fields.update(kw)
    return {"test": WeightsFile("test", "ckpt.bin", "test checkpoint", "the local test server", **fields)}


def fetch(registry, tmp_path):
    return download(["test"], tmp_path, progress=False, opener=opener, registry=registry)


def test_full_download_checks_sha256_and_skips_a_verified_file(server, tmp_path):
    handler, base = server
    out = fetch(reg(base), tmp_path)
    assert out == {"test": tmp_path / "ckpt.bin"} and out["test"].read_bytes() == PAYLOAD
    assert not (tmp_path / "ckpt.bin.part").exists()
    assert handler.log == [("/ckpt.bin", None, len(PAYLOAD))]
    fetch(reg(base), tmp_path)  # already there and verified
    assert len(handler.log) == 1


def test_resume_requests_only_the_missing_bytes(server, tmp_path):
    handler, base = server
    (tmp_path / "ckpt.bin.part").write_bytes(PAYLOAD[:100_000])
    fetch(reg(base), tmp_path)
    assert handler.log == [("/ckpt.bin", "bytes=100000-", len(PAYLOAD) - 100_000)]
    assert (tmp_path / "ckpt.bin").read_bytes() == PAYLOAD


def test_server_ignoring_range_restarts_and_gives_the_right_file(server, tmp_path):
    handler, base = server
    handler.mode = "ignore_range"
    (tmp_path / "ckpt.bin.part").write_bytes(PAYLOAD[:100_000])
    fetch(reg(base), tmp_path)
    assert handler.log == [("/ckpt.bin", "bytes=100000-", len(PAYLOAD))]
    assert (tmp_path / "ckpt.bin").read_bytes() == PAYLOAD


def test_truncated_transfer_errors_keeps_no_final_file_and_resumes(server, tmp_path):
    handler, base = server
    handler.mode = "truncate"
    with pytest.raises(WeightsDownloadError) as err:
        fetch(reg(base), tmp_path)
    msg = str(err.value)
    assert isinstance(err.value, InputError) and not isinstance(err.value, WeightsChecksumError)
    assert "ckpt.bin" in msg and f"expected {len(PAYLOAD)} bytes, got {len(PAYLOAD) // 2}" in msg
    assert not (tmp_path / "ckpt.bin").exists()
    assert (tmp_path / "ckpt.bin.part").stat().st_size == len(PAYLOAD) // 2
    handler.mode = "ok"  # the next try resumes the .part
    fetch(reg(base), tmp_path)
    assert handler.log[-1] == ("/ckpt.bin", f"bytes={len(PAYLOAD) // 2}-", len(PAYLOAD) - len(PAYLOAD) // 2)
    assert (tmp_path / "ckpt.bin").read_bytes() == PAYLOAD


def test_truncated_transfer_of_unknown_size_is_caught_from_content_length(server, tmp_path):
    handler, base = server
    handler.mode = "truncate"
    with pytest.raises(WeightsDownloadError, match="cut short"):
        fetch(reg(base, size=None, sha256=None), tmp_path)
    assert not (tmp_path / "ckpt.bin").exists()


def test_corrupted_transfer_raises_checksum_error_and_leaves_nothing(server, tmp_path):
    handler, base = server
    handler.mode = "corrupt"
    with pytest.raises(WeightsChecksumError) as err:
        fetch(reg(base), tmp_path)
    msg = str(err.value)
    assert "ckpt.bin" in msg and SHA in msg and "got" in msg
    assert not (tmp_path / "ckpt.bin").exists() and not (tmp_path / "ckpt.bin.part").exists()


def test_md5_prefix_is_a_partial_check(server, tmp_path):
    handler, base = server
    fetch(reg(base, sha256=None, md5_prefix=MD5[:6]), tmp_path)
    assert verify(["test"], tmp_path, registry=reg(base, sha256=None, md5_prefix=MD5[:6]))["test"].status == "ok"
    (tmp_path / "ckpt.bin").unlink()
    bad = "000000" if MD5[:6] != "000000" else "111111"
    with pytest.raises(WeightsChecksumError, match="md5"):
        fetch(reg(base, sha256=None, md5_prefix=bad), tmp_path)
    assert not (tmp_path / "ckpt.bin").exists()


def test_http_error_and_unreachable_server_are_input_errors(server, tmp_path):
    _, base = server
    with pytest.raises(WeightsDownloadError, match="HTTP 404"):
        fetch(reg(base, url=f"{base}/nothing"), tmp_path)
    with pytest.raises(WeightsDownloadError, match="cannot reach"):
        fetch(reg(base, url="http://127.0.0.1:9/ckpt.bin"), tmp_path)


def test_verify_statuses(tmp_path):
    files = {
        "good": WeightsFile("good", "good.bin", "d", "s", size=len(PAYLOAD), sha256=SHA),
        "short": WeightsFile("short", "short.bin", "d", "s", size=len(PAYLOAD), sha256=SHA),
        "bad": WeightsFile("bad", "bad.bin", "d", "s", size=len(PAYLOAD), sha256=SHA),
        "gone": WeightsFile("gone", "gone.bin", "d", "s", size=len(PAYLOAD), sha256=SHA),
        "open": WeightsFile("open", "open.bin", "d", "s"),
    }
    (tmp_path / "good.bin").write_bytes(PAYLOAD)
    (tmp_path / "short.bin").write_bytes(PAYLOAD[:-1])
    (tmp_path / "bad.bin").write_bytes(PAYLOAD[::-1])
    (tmp_path / "open.bin").write_bytes(b"anything")
    st = verify(directory=tmp_path, registry=files)
    assert {k: v.status for k, v in st.items()} == {
        "good": "ok",
        "short": "size mismatch",
        "bad": "checksum mismatch",
        "gone": "missing",
        "open": "unverifiable",
    }
    assert "not published" in st["open"].detail and str(len(PAYLOAD) - 1) in st["short"].detail
    assert list(verify(["bad"], tmp_path, registry=files)) == ["bad"]
    with pytest.raises(InputError, match="unknown weights"):
        verify(["nope"], tmp_path, registry=files)


def test_weights_path_message_names_file_folder_and_source(tmp_path):
    with pytest.raises(WeightsMissing) as err:
        weights_path("sam-vit-b", tmp_path)
    msg = str(err.value)
    assert "sam_vit_b_01ec64.pth" in msg and str(tmp_path) in msg
    assert "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_b_01ec64.pth" in msg
    assert "sam6d weights download sam-vit-b" in msg
    with pytest.raises(WeightsMissing, match="1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7"):
        weights_path("sam6d-pem", tmp_path)


def test_env_var_is_honoured(server, tmp_path, monkeypatch):
    _, base = server
    monkeypatch.setenv("SAM6D_WEIGHTS", str(tmp_path / "env"))
    assert weights_dir() == tmp_path / "env" and weights_dir(tmp_path) == tmp_path
    out = download("test", progress=False, opener=opener, registry=reg(base))
    assert out["test"] == tmp_path / "env" / "ckpt.bin"
    assert verify(registry=reg(base))["test"].status == "ok"
    assert weights_path("test", registry=reg(base)) == tmp_path / "env" / "ckpt.bin"


def test_pem_is_not_downloadable_and_says_how_to_get_it(tmp_path):
    with pytest.raises(WeightsNotDownloadable) as err:
        download(["sam6d-pem"], tmp_path, progress=False, opener=lambda req: pytest.fail("no network"))
    msg = str(err.value)
    assert "1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7" in msg and str(tmp_path) in msg and "\n" not in msg
    with pytest.raises(InputError, match="unknown weights 'nope'"):
        download(["nope"], tmp_path, progress=False, opener=lambda req: pytest.fail("no network"))


def test_registry_table_is_complete_and_honest():
    expected = {
        "sam_vit_h_4b8939.pth",
        "sam_vit_l_0b3195.pth",
        "sam_vit_b_01ec64.pth",
        "FastSAM-x.pt",
        "FastSAM-s.pt",
        "sam-6d-pem-base.pth",
        "mae_pretrain_vit_base.pth",
    } | {f"dinov2_vit{v}14_pretrain.pth" for v in "sblg"}
    assert {e.filename for e in REGISTRY.values()} == expected
    for name, e in REGISTRY.items():
        assert e.name == name
        assert e.url is not None or e.manual, name
        assert e.sha256 is None or re.fullmatch(r"[0-9a-f]{64}", e.sha256), name
        if e.filename.startswith("sam_vit"):
            assert e.url.endswith("/segment_anything/" + e.filename)
            assert e.md5_prefix == e.filename.rsplit("_", 1)[1].split(".")[0]
        if e.filename.startswith("dinov2"):
            assert e.url == f"https://dl.fbaipublicfiles.com/dinov2/{e.filename[:13]}/{e.filename}"
    assert REGISTRY["sam6d-pem"].url is None
    assert REGISTRY["mae-vit-base"].url == "https://dl.fbaipublicfiles.com/mae/pretrain/mae_pretrain_vit_base.pth"


def test_cli_list_download_verify(server, tmp_path, monkeypatch, capsys):
    from sam6d.cli import main

    _, base = server
    assert main(["weights", "list", "--weights-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "sam_vit_h_4b8939.pth" in out and "not published" in out and str(tmp_path) in out

    assert main(["weights", "download", "nope", "--dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown weights 'nope'" in err and "sam6d weights list" in err

    assert main(["weights", "download", "sam6d-pem", "--dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "1joW9IvwsaRJYxoUmGo68dBVg-HcFNyI7" in err

    monkeypatch.setitem(REGISTRY, "test", reg(base)["test"])
    monkeypatch.setattr(F, "_default_opener", opener)
    assert main(["weights", "download", "test", "--dir", str(tmp_path)]) == 0
    assert (tmp_path / "ckpt.bin").read_bytes() == PAYLOAD
    assert main(["weights", "verify", "test", "--dir", str(tmp_path)]) == 0
    assert "ok" in capsys.readouterr().out
    assert main(["weights", "verify", "--dir", str(tmp_path)]) == 0  # missing files are fine here
    assert main(["weights", "verify", "sam-vit-b", "--dir", str(tmp_path)]) == 2
    assert "sam6d weights download sam-vit-b" in capsys.readouterr().err
    (tmp_path / "ckpt.bin").write_bytes(b"x" * len(PAYLOAD))
    assert main(["weights", "verify", "--dir", str(tmp_path)]) == 2
    assert "checksum mismatch" in capsys.readouterr().out


def test_complete_part_of_unknown_size_is_finished_on_416(server, tmp_path):
    handler, base = server
    (tmp_path / "ckpt.bin.part").write_bytes(PAYLOAD)
    fetch(reg(base, size=None, sha256=None), tmp_path)
    assert handler.log == [("/ckpt.bin", f"bytes={len(PAYLOAD)}-", 0)]
    assert (tmp_path / "ckpt.bin").read_bytes() == PAYLOAD
