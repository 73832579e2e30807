"""Safe extraction of a dataset uploaded as a zip archive from the browser.

Rejected, before anything is written: archives larger than a limit (compressed or
uncompressed, against zip bombs), too many entries, entries that escape the target folder
(absolute paths, ``..``, drive letters), links and other special files, and files that are
neither images nor camera/metadata files of the supported layouts. Images must really be
images (their magic bytes are checked). Extraction goes to a fresh folder inside the data
root; a failure removes it.
"""

from __future__ import annotations

import io
import shutil
import stat
import zipfile
from pathlib import Path, PurePosixPath

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}
META_SUFFIXES = {".txt", ".json", ".npz"}
MAGIC = {".png": (b"\x89PNG\r\n\x1a\n",), ".jpg": (b"\xff\xd8\xff",), ".jpeg": (b"\xff\xd8\xff",)}


class UploadError(ValueError):
    """An uploaded archive was rejected (one-line reason)."""


def _safe_name(name: str) -> PurePosixPath:
    if "\\" in name or ":" in name:
        raise UploadError(f"{name!r}: backslashes and drive letters are not allowed in archive entries")
    p = PurePosixPath(name)
    if p.is_absolute() or any(part in ("..", "") for part in p.parts if part != "."):
        raise UploadError(f"{name!r}: entry escapes the target folder")
    return p


def safe_extract(
    data: bytes,
    data_root: Path,
    name: str,
    max_bytes: int = 512 * 1024 * 1024,
    max_entries: int = 10_000,
) -> Path:
    """Extract an uploaded zip into ``data_root / name`` after checking every entry.

    Args:
        data: the archive's bytes.
        data_root: folder the studio may read datasets from; nothing is written outside it.
        name: name of the new dataset folder (a single path component).
        max_bytes: limit on the archive size and on its total uncompressed size.
        max_entries: limit on the number of entries.

    Returns:
        The folder the dataset was extracted to.
    """
    if len(data) > max_bytes:
        raise UploadError(f"archive is {len(data) / 1e6:.1f} MB, larger than the {max_bytes / 1e6:.0f} MB limit")
    if not name or "/" in name or "\\" in name or name in (".", ".."):
        raise UploadError(f"{name!r}: not a valid dataset folder name")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile:
        raise UploadError("not a zip archive") from None
    infos = zf.infolist()
    if len(infos) > max_entries:
        raise UploadError(f"archive has {len(infos)} entries, more than {max_entries}")
    total = 0
    plan: list[tuple[zipfile.ZipInfo, PurePosixPath]] = []
    for info in infos:
        p = _safe_name(info.filename)
        mode = info.external_attr >> 16
        if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):  # 0: no Unix type recorded
            raise UploadError(f"{info.filename!r}: links and special files are not allowed")
        if info.is_dir():
            continue
        suffix = p.suffix.lower()
        if p.name.startswith(".") or p.parts[0] == "__MACOSX":
            continue  # OS metadata (.DS_Store, resource forks): skipped, not extracted
        if suffix not in IMAGE_SUFFIXES | META_SUFFIXES:
            raise UploadError(f"{info.filename!r}: only images (png, jpg) and camera files (txt, json, npz) are allowed")
        total += info.file_size
        if total > max_bytes:
            raise UploadError(f"archive expands to more than the {max_bytes / 1e6:.0f} MB limit")
        plan.append((info, p))
    if not plan:
        raise UploadError("archive holds no dataset files")

    root = Path(data_root).resolve()
    dest = (root / name).resolve()
    if dest.parent != root:
        raise UploadError(f"{name!r}: not a valid dataset folder name")
    if dest.exists():
        raise UploadError(f"{dest}: a dataset of that name already exists")
    # strip one common top-level folder ("scan65/..." -> "...")
    tops = {p.parts[0] for _, p in plan}
    strip = len(tops) == 1 and all(len(p.parts) > 1 for _, p in plan)
    dest.mkdir(parents=True)
    try:
        for info, p in plan:
            rel = PurePosixPath(*p.parts[1:]) if strip else p
            target = (dest / rel).resolve()
            if dest not in target.parents:
                raise UploadError(f"{info.filename!r}: entry escapes the target folder")
            with zf.open(info) as src:
                content = src.read(max_bytes + 1)
            if len(content) != info.file_size:
                raise UploadError(f"{info.filename!r}: size does not match the archive's directory")
            magic = MAGIC.get(p.suffix.lower())
            if magic and not content.startswith(magic):
                raise UploadError(f"{info.filename!r}: not a {p.suffix.lower()[1:].upper()} image")
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(content)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return dest


def resolve_inside(data_root: Path, text: str) -> Path:
    """A path typed into a GUI field, accepted only if it lies inside ``data_root``."""
    root = Path(data_root).resolve()
    p = (root / text).resolve() if not Path(text).is_absolute() else Path(text).resolve()
    if p != root and root not in p.parents:
        raise UploadError(f"{text!r}: outside the data folder {root}")
    return p
