"""Dataset uploads: hostile archives are rejected and leave nothing behind."""

from __future__ import annotations

import io
import stat
import zipfile

import imageio.v3 as iio
import numpy as np
import pytest

from studio.ui.upload import UploadError, resolve_inside, safe_extract


def _png() -> bytes:
    buf = io.BytesIO()
    iio.imwrite(buf, np.zeros((4, 4, 4), np.uint8), extension=".png")
    return buf.getvalue()


def _zip(entries: dict[str, bytes], link: str | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for n, d in entries.items():
            z.writestr(n, d)
        if link:
            info = zipfile.ZipInfo(link)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            z.writestr(info, "/etc/passwd")
    return buf.getvalue()


def test_a_good_archive_extracts_inside_the_root(tmp_path):
    data = _zip({"scene/views/000.png": _png(), "scene/views/000_k.txt": b"1 0 0\n0 1 0\n0 0 1\n", "scene/.DS_Store": b"x"})
    dest = safe_extract(data, tmp_path, "upload1")
    assert (dest / "views" / "000.png").exists() and (dest / "views" / "000_k.txt").exists()
    assert not (dest / ".DS_Store").exists()


@pytest.mark.parametrize(
    "entries, link, reason",
    [
        ({"../evil.png": _png()}, None, "escapes"),
        ({"/abs/evil.png": _png()}, None, "escapes"),
        ({"a/../../evil.png": _png()}, None, "escapes"),
        ({"views/000.png": _png()}, "views/link.png", "links"),
        ({"views/run.sh": b"#!/bin/sh\nrm -rf /"}, None, "only images"),
        ({"views/000.png": b"not really a png"}, None, "not a PNG"),
        ({}, None, "no dataset files"),
    ],
)
def test_hostile_archives_are_rejected_and_nothing_is_written(tmp_path, entries, link, reason):
    with pytest.raises(UploadError, match=reason):
        safe_extract(_zip(entries, link), tmp_path / "root", "up")
    assert not (tmp_path / "root" / "up").exists()
    assert not (tmp_path / "evil.png").exists()


def test_size_limits_and_zip_bombs(tmp_path):
    big = _zip({"views/000.txt": b"0" * 2_000_000})  # compresses to a few kB
    with pytest.raises(UploadError, match="expands"):
        safe_extract(big, tmp_path, "bomb", max_bytes=1_000_000)
    with pytest.raises(UploadError, match="larger than"):
        safe_extract(b"x" * 2000, tmp_path, "huge", max_bytes=1000)
    with pytest.raises(UploadError, match="not a zip"):
        safe_extract(b"garbage", tmp_path, "garbage")
    with pytest.raises(UploadError, match="folder name"):
        safe_extract(_zip({"a.png": _png()}), tmp_path, "../outside")


def test_gui_paths_stay_inside_the_data_folder(tmp_path):
    (tmp_path / "scan").mkdir()
    assert resolve_inside(tmp_path, "scan") == (tmp_path / "scan").resolve()
    for bad in ("../", "/etc", "scan/../../x"):
        with pytest.raises(UploadError, match="outside"):
            resolve_inside(tmp_path, bad)
