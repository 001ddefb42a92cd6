"""Fetching registered checkpoints: resumable HTTP(S) transfers into ``<file>.part``, checked and
renamed only when complete (the registry, paths and checks are in ``sam6d.weights``)."""

from __future__ import annotations

import http.client
import os
import re
import urllib.error
import urllib.request
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

from .errors import InputError
from .weights import (
    _CHUNK,
    WeightsChecksumError,
    WeightsDownloadError,
    WeightsFile,
    WeightsNotDownloadable,
    _check,
    _lookup,
    weights_dir,
)

_TIMEOUT_S = 60


def _default_opener(request: urllib.request.Request):
    return urllib.request.urlopen(request, timeout=_TIMEOUT_S)


_CONTENT_RANGE = re.compile(r"bytes\s+(\d+)-(\d+)/(\d+|\*)")


def _transfer(entry: WeightsFile, part: Path, opener: Callable, progress: bool) -> int | None:
    """Fill ``part`` from ``entry.url``, resuming it if it exists. Returns the server's total size."""
    from tqdm import tqdm

    have = part.stat().st_size if part.exists() else 0
    if entry.size is not None and have > entry.size:
        part.unlink()
        have = 0
    if entry.size is not None and have == entry.size:
        return entry.size  # complete .part from an earlier run
    assert entry.url is not None  # download() refuses entries without a url before getting here
    req = urllib.request.Request(entry.url, headers={"User-Agent": "sam6d-weights"})
    if have:
        req.add_header("Range", f"bytes={have}-")
    try:
        resp = opener(req)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:  # .part already holds the whole file
            m = re.search(r"/(\d+)", exc.headers.get("Content-Range", "") or "")
            if m and int(m.group(1)) == have:
                return have
            part.unlink()  # unusable .part: start over once
            return _transfer(entry, part, opener, progress)
        raise WeightsDownloadError(
            f"downloading {entry.filename} from {entry.url} failed: HTTP {exc.code} "
            f"{exc.reason}; try again later or fetch it by hand from {entry.source}"
        ) from exc
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise WeightsDownloadError(
            f"cannot reach {entry.url} for {entry.filename} ({reason}); check the "
            f"network or fetch it by hand from {entry.source}"
        ) from exc
    with resp:
        status = getattr(resp, "status", None) or resp.getcode()
        total = None
        if have and status == 206:
            m = _CONTENT_RANGE.match(resp.headers.get("Content-Range", "") or "")
            if not m or int(m.group(1)) != have:
                raise WeightsDownloadError(
                    f"downloading {entry.filename}: server answered the resume request at byte {have} with "
                    f"Content-Range '{resp.headers.get('Content-Range')}'; delete {part} and try again"
                )
            total = int(m.group(3)) if m.group(3) != "*" else None
            mode = "ab"
        else:  # 200: Range ignored (or fresh start)
            have, mode = 0, "wb"
            length = resp.headers.get("Content-Length")
            total = int(length) if length and length.isdigit() else None
        expected = entry.size if entry.size is not None else total
        bar = tqdm(
            total=expected,
            initial=have,
            unit="B",
            unit_scale=True,
            unit_divisor=1024,
            desc=entry.filename,
            disable=not progress,
            leave=False,
        )
        try:
            with open(part, mode) as f:
                while True:
                    try:
                        block = resp.read(_CHUNK)
                    except http.client.IncompleteRead as exc:  # connection closed before Content-Length
                        f.write(exc.partial)
                        bar.update(len(exc.partial))
                        break
                    except OSError as exc:
                        raise WeightsDownloadError(
                            f"downloading {entry.filename} stopped ({exc}); run the download again to resume "
                            f"from {part}"
                        ) from exc
                    if not block:
                        break
                    f.write(block)
                    bar.update(len(block))
                f.flush()
                os.fsync(f.fileno())
        finally:
            bar.close()
    return total


def download(
    names: Iterable[str] | str,
    directory: str | Path | None = None,
    *,
    progress: bool = True,
    opener: Callable | None = None,
    registry: Mapping[str, WeightsFile] | None = None,
) -> dict[str, Path]:
    """Fetch registered weights into the weights directory; returns ``{name: path}``.

    Files already there that pass :func:`verify` are skipped. Each transfer goes to ``<file>.part``
    (resumed with an HTTP Range request if it exists; a server that ignores Range restarts it), is
    checked for size and checksum where they are known, then renamed atomically. A short transfer
    keeps the ``.part`` for the next try; a wrong checksum deletes it. ``opener(request)`` opens a
    ``urllib.request.Request`` (default: ``urllib.request.urlopen`` with a 60 s timeout).
    """
    names = [names] if isinstance(names, str) else list(names)
    if not names:
        raise InputError("no weights named; pick names from `sam6d weights list`")
    entries = [_lookup(n, registry) for n in names]  # fail on a typo before fetching anything
    folder = weights_dir(directory)
    opener = opener or _default_opener
    out = {}
    for entry in entries:
        final = folder / entry.filename
        if final.is_file():
            st = _check(entry, final)
            if st.ok:
                out[entry.name] = final
                continue
            # a damaged file stays where it is until a verified copy replaces it
        if entry.url is None:
            raise WeightsNotDownloadable(
                f"{entry.filename} ({entry.description}) has no direct download URL: {entry.manual or entry.source}"
                f", then put it in {folder} (or pass --dir / set SAM6D_WEIGHTS)"
            )
        folder.mkdir(parents=True, exist_ok=True)
        part = final.with_name(final.name + ".part")
        total = _transfer(entry, part, opener, progress)
        got = part.stat().st_size if part.exists() else 0
        expected = entry.size if entry.size is not None else total
        if expected is not None and got < expected:
            raise WeightsDownloadError(
                f"download of {entry.filename} was cut short: expected {expected} bytes, got {got}; run the "
                f"download again to resume from {part}"
            )
        st = _check(entry, part, expected_size=expected)
        if st.status == "size mismatch":
            part.unlink()
            raise WeightsDownloadError(
                f"download of {entry.filename} has the wrong size: {st.detail}; "
                f"the partial file was deleted, run the download again"
            )
        if st.status == "checksum mismatch":
            part.unlink()
            raise WeightsChecksumError(
                f"download of {entry.filename} is corrupted: {st.detail}; the partial "
                f"file was deleted, run the download again"
            )
        os.replace(part, final)
        out[entry.name] = final
    return out
