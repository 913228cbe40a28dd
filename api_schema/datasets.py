"""Batch-evaluation datasets: detect and validate the three layouts, place an item's truth.

Three layouts (docs/datasets.md has the trees and the camera conventions):

- ``consistent4d``: one folder per object with ``input/`` (frames ``0.png, 1.png, ...``)
  or ``input.mp4``, the test views ``eval_0/ .. eval_3/`` (frames ``0.png ...``, as many
  as the input) and optionally ``cameras.json`` (per object, or one at the dataset root):
  ``{"eval_0": {"azimuth": deg, "elevation": deg, "distance": float, "fov": deg}, ...}``.
  Without it, :data:`CONSISTENT4D_DEFAULT_CAMERAS`.
- ``synth``: a ``dm4d synth`` output folder (``cameras.json``, ``ref.mp4``,
  ``gt_meshes.npz``, ``ref_rgba/``, ``views/``), or a folder of such folders.
- ``videos``: a folder of video files (``.mp4 .mov .webm .mkv .avi``), no truth.

Detection, in this order, on the dataset root ``R`` (hidden names and ``__MACOSX`` are
ignored everywhere):

1. ``R/cameras.json`` and ``R/gt_meshes.npz`` exist: ``R`` is one synth item.
2. ``R`` holds ``input/``, ``input.mp4`` or an ``eval_*`` folder: ``R`` is one
   Consistent4D object.
3. ``R`` holds only files: all videos is the videos layout; anything else is an error.
4. ``R`` holds folders: each must be a synth folder (rule 1) or a Consistent4D object
   (rule 2), all of the same kind. Beside them only ``cameras.json`` (Consistent4D) and
   ``README*`` / ``LICENSE*`` files may sit at the root.

:func:`scan_dataset` raises one :class:`DatasetError` for the first problem found, naming
the item and saying what is wrong with paths relative to the dataset root (never a
server path). :func:`place_truth` copies (hard-links where it can) an item's truth into
the one normalized folder the evaluate stage reads (``pipeline/stages/truth.py``).
:func:`extract_dataset_zip` unpacks an uploaded zip safely.

Pure stdlib + pydantic: sizes come from the PNG header and frame counts of ``.mp4`` from
the MP4 sample table, both read here without an image or video library.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import stat
import struct
import zipfile
import zlib
from pathlib import Path, PurePosixPath
from typing import Annotated, Literal, TypeGuard

from pydantic import BaseModel, ConfigDict, Field, ValidationError

Layout = Literal["consistent4d", "synth", "videos"]
VIDEO_EXTS = (".mp4", ".mov", ".webm", ".mkv", ".avi")
INPUT_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".webp", ".bmp")
EVAL_VIEWS = ("eval_0", "eval_1", "eval_2", "eval_3")
# the reference camera of docs/conventions.md (pipeline.conventions.cameras; a test checks
# these equal the pipeline's)
REFERENCE_DISTANCE = 3.8
REFERENCE_FOV_DEG = 20.0
# eval_k at azimuth k * 90 deg on the reference orbit: our assumption for the public
# Consistent4D test set, which ships no camera file (docs/datasets.md)
CONSISTENT4D_DEFAULT_CAMERAS: dict[str, dict[str, float]] = {
    view: {
        "azimuth": 90.0 * k,
        "elevation": 0.0,
        "distance": REFERENCE_DISTANCE,
        "fov": REFERENCE_FOV_DEG,
    }
    for k, view in enumerate(EVAL_VIEWS)
}
DEFAULT_MAX_ITEMS = 1000
TRUTH_FILE = "truth.json"
MESHES_FILE = "gt_meshes.npz"
SYNTH_CAMERAS_FILE = "cameras.json"
REF_FOLDER = "ref"
_NAME_RE = re.compile(r"[^\x00-\x1f\x7f/\\]{1,128}")
_VIEW_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_SYNTH_FRAME_RE = re.compile(r"frame_(\d{4,})\.png")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_IGNORED_ROOT_FILES = ("readme", "license", "licence")


class DatasetError(ValueError):
    """A dataset that cannot be used: ``item`` (None for the dataset as a whole) and the
    ``problem``. ``code`` is the API error code the service answers with."""

    def __init__(self, item: str | None, problem: str, code: str = "invalid_dataset") -> None:
        self.item = item
        self.problem = problem
        self.code = code
        super().__init__(f"item {item!r}: {problem}" if item is not None else problem)


class ViewSource(BaseModel):
    """One ground-truth view of an item as found in the dataset."""

    model_config = ConfigDict(frozen=True)

    name: str
    frames: list[Path]  # source files, frame i at index i
    azimuth: float  # degrees
    elevation: float  # degrees
    distance: float
    fov: float  # vertical field of view, degrees
    width: int
    height: int


class TruthSource(BaseModel):
    """What an item's truth is made of; :func:`place_truth` turns it into the folder."""

    model_config = ConfigDict(frozen=True)

    views: dict[str, ViewSource]  # the test views
    ref: ViewSource | None = None  # the reference (input) view with alpha, when there is one
    meshes: Path | None = None  # gt_meshes.npz (synth)
    synth_cameras: Path | None = None  # the synth folder's cameras.json
    fps: float | None = None


class DatasetItem(BaseModel):
    model_config = ConfigDict(frozen=True)

    name: str
    input: Path  # a video file or a folder of frames: the job's input
    truth: TruthSource | None
    input_frames: int | None = None  # None when the container's header does not say
    # a frame-folder input's files in frame order (0.png, 1.png, ..., 10.png: numeric, not
    # by name); None for a video input
    input_files: list[Path] | None = None


class Dataset(BaseModel):
    model_config = ConfigDict(frozen=True)

    layout: Layout
    root: Path
    items: list[DatasetItem]


Angle = Annotated[float, Field(strict=True, allow_inf_nan=False)]


class Consistent4DCamera(BaseModel):
    """One entry of a Consistent4D ``cameras.json`` (docs/datasets.md)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    azimuth: Annotated[Angle, Field(ge=-360.0, le=360.0)]
    elevation: Annotated[Angle, Field(gt=-90.0, lt=90.0)]
    distance: Annotated[Angle, Field(gt=0.0, le=1000.0)] = REFERENCE_DISTANCE
    fov: Annotated[Angle, Field(gt=0.0, lt=180.0)] = REFERENCE_FOV_DEG


# --- public entry points ---------------------------------------------------------------


def scan_dataset(root: Path, *, max_items: int = DEFAULT_MAX_ITEMS) -> Dataset:
    """Detect the layout of the dataset folder ``root`` (module docstring) and validate every
    item; raises :class:`DatasetError` for the first problem."""
    given = Path(root)
    if not given.is_dir():
        raise DatasetError(None, "the dataset is not a folder")
    scan = _Scan(given.resolve())
    layout, items = scan.detect()
    if len(items) > max_items:
        raise DatasetError(
            None, f"the dataset has {len(items)} items; at most {max_items} are accepted"
        )
    seen: dict[str, str] = {}
    for it in items:
        key = it.name.casefold()
        if key in seen:
            raise DatasetError(it.name, f"duplicate item name (also {seen[key]!r})")
        seen[key] = it.name
    return Dataset(layout=layout, root=scan.root, items=items)


def place_truth(item: DatasetItem, dest: Path) -> None:
    """Copy (hard-link where possible) ``item``'s truth into ``dest`` in the normalized form:

    ``dest/views/<view>/frame_%04d.png``, ``dest/ref/frame_%04d.png`` (the reference view,
    when the dataset has one with alpha), ``dest/gt_meshes.npz`` and ``dest/cameras.json``
    (synth: the folder's cameras.json with the folders rewritten to these), and last
    ``dest/truth.json`` (docs/datasets.md), written atomically."""
    truth = item.truth
    if truth is None:
        raise DatasetError(item.name, "has no ground truth (a videos-layout item)")
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    views = {}
    for name, view in truth.views.items():
        views[name] = _place_view(view, dest, f"views/{name}")
    ref = _place_view(truth.ref, dest, REF_FOLDER) if truth.ref is not None else None
    meshes = None
    if truth.meshes is not None:
        _link_or_copy(truth.meshes, dest / MESHES_FILE)
        meshes = MESHES_FILE
    if truth.synth_cameras is not None:
        cams = json.loads(truth.synth_cameras.read_text())
        for name, entry in cams["views"].items():
            entry["folder"] = REF_FOLDER if name == "ref" else f"views/{name}"
            entry.pop("video", None)
        _write_json(dest / SYNTH_CAMERAS_FILE, cams)
    layout = "synth" if truth.synth_cameras is not None else "consistent4d"
    _write_json(
        dest / TRUTH_FILE,
        {
            "version": 1,
            "layout": layout,
            "item": item.name,
            "fps": truth.fps,
            "views": views,
            "ref": ref,
            "meshes": meshes,
        },
    )


def extract_dataset_zip(
    zip_path: Path, dest: Path, *, max_members: int = 20_000, max_bytes: int = 2 * 2**30
) -> Path:
    """Unpack the dataset archive ``zip_path`` into the new or empty folder ``dest`` and
    return the dataset root: ``dest``, or ``dest/<top>`` when every member lies under one
    top-level folder ``<top>`` (that folder is stripped as a wrapper; a wrapper that is
    itself an item, e.g. one synth folder, names the item).

    Refused, with :class:`DatasetError`, before anything is written: more than
    ``max_members`` entries (counted from the end record before ``zipfile`` reads the
    directory), declared sizes over ``max_bytes``, absolute names, ``..`` components,
    backslashes or drive letters, symlinks and other non-regular members, encrypted
    members, duplicate names. While unpacking, the bytes really written count against
    ``max_bytes`` whatever the headers said. ``__MACOSX/`` and hidden members are skipped.
    On an error the caller removes ``dest``."""
    zip_path, dest = Path(zip_path), Path(dest)
    try:
        declared = _zip_entry_count(zip_path)
        if declared > max_members:
            raise _too_many(declared, max_members)
        with zipfile.ZipFile(zip_path) as zf:
            infos = zf.infolist()
            if len(infos) > max_members:
                raise _too_many(len(infos), max_members)
            members = _checked_members(infos)
            total = sum(info.file_size for info, _ in members if not info.is_dir())
            if total > max_bytes:
                raise _too_big(max_bytes)
            if not any(not info.is_dir() for info, _ in members):
                raise DatasetError(None, "the archive holds no files")
            if dest.exists() and any(dest.iterdir()):
                raise DatasetError(None, "the extraction folder is not empty")
            dest.mkdir(parents=True, exist_ok=True)
            written = 0
            for info, parts in members:
                target = dest.joinpath(*parts)
                if info.is_dir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(info) as src, target.open("xb") as out:
                    while chunk := src.read(1 << 20):
                        written += len(chunk)
                        if written > max_bytes:
                            raise _too_big(max_bytes)
                        out.write(chunk)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, zlib.error) as exc:
        raise DatasetError(None, f"the archive is not a readable zip ({exc})") from None
    except NotImplementedError as exc:  # an unsupported compression method
        raise DatasetError(None, f"the archive uses an unsupported feature ({exc})") from None
    tops = {parts[0] for _, parts in members}
    if len(tops) == 1 and all(len(parts) > 1 for info, parts in members if not info.is_dir()):
        return dest / tops.pop()
    return dest


# --- zip checks ------------------------------------------------------------------------


def _too_many(count: int, limit: int) -> DatasetError:
    return DatasetError(
        None,
        f"the archive has {count} entries; at most {limit} are accepted",
        "archive_too_many_members",
    )


def _too_big(limit: int) -> DatasetError:
    return DatasetError(
        None, f"the archive unpacks to more than {limit} bytes", "archive_too_large"
    )


_EOCD = struct.Struct("<4s4H2LH")
_EOCD64_LOCATOR = struct.Struct("<4sLQL")
_EOCD64 = struct.Struct("<4sQ2H2L4Q")


def _zip_entry_count(path: Path) -> int:
    """The entry count the end-of-central-directory record (or its zip64 twin) declares,
    read without parsing the directory."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        tail_len = min(size, _EOCD.size + 0xFFFF)
        fh.seek(size - tail_len)
        tail = fh.read(tail_len)
        pos = tail.rfind(b"PK\x05\x06")
        if pos < 0 or tail_len - pos < _EOCD.size:
            raise zipfile.BadZipFile("no end of central directory record")
        entries = _EOCD.unpack_from(tail, pos)[4]
        end = size - tail_len + pos
        if end >= _EOCD64_LOCATOR.size + _EOCD64.size:
            fh.seek(end - _EOCD64_LOCATOR.size)
            if fh.read(4) == b"PK\x06\x07":
                fh.seek(end - _EOCD64_LOCATOR.size - _EOCD64.size)
                rec = fh.read(_EOCD64.size)
                if len(rec) == _EOCD64.size and rec[:4] == b"PK\x06\x06":
                    entries = max(entries, _EOCD64.unpack(rec)[7])
    return int(entries)


def _checked_members(infos: list[zipfile.ZipInfo]) -> list[tuple[zipfile.ZipInfo, tuple]]:
    out: list[tuple[zipfile.ZipInfo, tuple]] = []
    seen: set[tuple] = set()
    for info in infos:
        name = info.orig_filename
        shown = name[:200]
        if "\x00" in name or "\\" in name:
            raise DatasetError(None, f"archive member {shown!r}: backslashes or NUL in the name")
        if name.startswith("/") or re.match(r"[A-Za-z]:", name):
            raise DatasetError(None, f"archive member {shown!r}: an absolute path")
        parts = tuple(p for p in PurePosixPath(name).parts if p not in ("", "."))
        if ".." in parts:
            raise DatasetError(None, f"archive member {shown!r}: '..' in the path")
        if not parts:
            continue
        mode = info.external_attr >> 16
        if stat.S_ISLNK(mode):
            raise DatasetError(None, f"archive member {shown!r}: a symbolic link")
        if stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):  # 0: no type recorded
            raise DatasetError(None, f"archive member {shown!r}: not a regular file")
        if info.flag_bits & 0x1:
            raise DatasetError(None, f"archive member {shown!r}: encrypted")
        if parts[0] == "__MACOSX" or any(p.startswith(".") for p in parts):
            continue
        if parts in seen and not info.is_dir():
            raise DatasetError(None, f"archive member {shown!r}: a duplicate name")
        seen.add(parts)
        out.append((info, parts))
    # a file and a folder of the same name cannot both be written
    dirs = {parts[:i] for _, parts in out for i in range(1, len(parts))}
    for info, parts in out:
        if not info.is_dir() and parts in dirs:
            raise DatasetError(None, f"archive member {'/'.join(parts)!r}: a file and a folder")
    return out


# --- image and video headers -----------------------------------------------------------


def _png_header(path: Path) -> tuple[int, int]:
    """(width, height) from the IHDR chunk; ValueError when ``path`` is not a PNG."""
    with path.open("rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != _PNG_MAGIC or head[12:16] != b"IHDR":
        raise ValueError("not a PNG file")
    width, height = struct.unpack(">II", head[16:24])
    if width < 1 or height < 1:
        raise ValueError("a PNG with no pixels")
    return int(width), int(height)


_MP4_CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl"}


def mp4_video_info(path: Path) -> tuple[int, float | None] | None:
    """(frames, fps) of the first video track of an MP4/MOV from its sample table; None
    when the file has no such table (e.g. a fragmented MP4) or is not an MP4 at all."""
    try:
        with path.open("rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            moov = None
            pos = 0
            while pos + 8 <= size:
                fh.seek(pos)
                kind, start, end = _box_header(fh, pos, size)
                if kind == b"moov":
                    if end - start > 64 * 2**20:
                        return None
                    fh.seek(start)
                    moov = fh.read(end - start)
                    break
                pos = end
    except (OSError, ValueError, struct.error):
        return None
    if moov is None:
        return None
    try:
        for trak in _boxes(moov, b"trak"):
            mdia = next(_boxes(trak, b"mdia"), None)
            if mdia is None:
                continue
            hdlr = next(_boxes(mdia, b"hdlr"), None)
            if hdlr is None or hdlr[8:12] != b"vide":
                continue
            stsz = _find(mdia, (b"minf", b"stbl", b"stsz"))
            if stsz is None:
                return None
            count = struct.unpack(">I", stsz[8:12])[0]
            if count == 0:
                return None
            mdhd = next(_boxes(mdia, b"mdhd"), None)
            stts = _find(mdia, (b"minf", b"stbl", b"stts"))
            fps = None
            if mdhd is not None and stts is not None:
                offset = 20 if mdhd[0] == 1 else 12
                timescale = struct.unpack(">I", mdhd[offset : offset + 4])[0]
                # the most common sample duration (the mdhd duration may count a B-frame
                # delay; the time-to-sample table does not)
                n = struct.unpack(">I", stts[4:8])[0]
                runs = [struct.unpack(">II", stts[8 + 8 * i : 16 + 8 * i]) for i in range(n)]
                delta = max(runs, key=lambda r: r[0])[1] if runs else 0
                if timescale and delta:
                    fps = timescale / delta
            return int(count), fps
    except (ValueError, struct.error, IndexError):
        return None
    return None


def _box_header(fh, pos: int, size: int) -> tuple[bytes, int, int]:
    head = fh.read(8)
    if len(head) < 8:
        raise ValueError("truncated box")
    length, kind = struct.unpack(">I4s", head)
    start = pos + 8
    if length == 1:
        length = struct.unpack(">Q", fh.read(8))[0]
        start += 8
    elif length == 0:
        length = size - pos
    if length < start - pos or pos + length > size:
        raise ValueError("bad box length")
    return kind, start, pos + length


def _boxes(data: bytes, kind: bytes):
    """Payloads of the child boxes of type ``kind`` in a box payload."""
    pos = 0
    while pos + 8 <= len(data):
        length, k = struct.unpack(">I4s", data[pos : pos + 8])
        start = pos + 8
        if length == 1:
            length = struct.unpack(">Q", data[pos + 8 : pos + 16])[0]
            start += 8
        elif length == 0:
            length = len(data) - pos
        if length < start - pos or pos + length > len(data):
            raise ValueError("bad box length")
        if k == kind:
            yield data[start : pos + length]
        pos += length


def _find(data: bytes, path: tuple[bytes, ...]) -> bytes | None:
    for kind in path:
        found = next(_boxes(data, kind), None)
        if found is None:
            return None
        data = found
    return data


# --- the scan --------------------------------------------------------------------------


def _visible(folder: Path) -> list[Path]:
    return sorted(
        (p for p in folder.iterdir() if not p.name.startswith(".") and p.name != "__MACOSX"),
        key=lambda p: p.name,
    )


class _Scan:
    def __init__(self, root: Path) -> None:
        self.root = root

    # paths in messages are relative to the dataset root: error bodies show no server paths
    def rel(self, path: Path) -> str:
        try:
            return path.relative_to(self.root).as_posix() or "."
        except ValueError:
            return path.name

    def inside(self, path: Path, item: str | None) -> Path:
        """``path`` resolved; a symlink that leads out of the dataset is an error."""
        real = path.resolve()
        if real != self.root and self.root not in real.parents:
            raise DatasetError(item, f"{self.rel(path)} is a link that leads out of the dataset")
        return real

    def detect(self) -> tuple[Layout, list[DatasetItem]]:
        root = self.root
        if _is_synth(root):
            return "synth", [self.synth_item(root, root.name)]
        if _is_c4d(root):
            return "consistent4d", [self.c4d_item(root, root.name, None)]
        entries = _visible(root)
        if not entries:
            raise DatasetError(None, "the dataset folder is empty")
        for p in entries:
            self.inside(p, p.name if p.is_dir() else p.stem)
        dirs = [p for p in entries if p.is_dir()]
        files = [p for p in entries if not p.is_dir()]
        if not dirs:
            for p in files:
                if p.suffix.lower() not in VIDEO_EXTS:
                    raise DatasetError(
                        None,
                        f"unknown layout: {p.name!r} is not a video "
                        f"({' '.join(VIDEO_EXTS)}) and there are no item folders",
                    )
            return "videos", [self.video_item(p) for p in files]
        root_cameras = None
        for p in files:
            if p.suffix.lower() in VIDEO_EXTS:
                raise DatasetError(
                    None,
                    f"unknown layout: video {p.name!r} beside item folders (a videos dataset "
                    "holds only videos)",
                )
            if p.name == "cameras.json":
                root_cameras = p
            elif not p.name.lower().startswith(_IGNORED_ROOT_FILES):
                raise DatasetError(None, f"unknown layout: unexpected file {p.name!r} at the root")
        kinds: dict[str, Path] = {}
        for d in dirs:
            if _is_synth(d):
                kinds.setdefault("synth", d)
            elif _is_c4d(d):
                kinds.setdefault("consistent4d", d)
            else:
                raise DatasetError(
                    d.name,
                    "not a Consistent4D object (no input/, input.mp4 or eval_k/) nor a dm4d "
                    "synth folder (no cameras.json with gt_meshes.npz)",
                )
        if len(kinds) > 1:
            raise DatasetError(
                None,
                f"unknown layout: mixes a dm4d synth folder ({kinds['synth'].name!r}) and a "
                f"Consistent4D object ({kinds['consistent4d'].name!r})",
            )
        if "synth" in kinds:
            if root_cameras is not None:
                raise DatasetError(None, "unexpected cameras.json at the root of synth folders")
            return "synth", [self.synth_item(d, d.name) for d in dirs]
        cams = self.read_c4d_cameras(root_cameras, None) if root_cameras else None
        return "consistent4d", [self.c4d_item(d, d.name, cams) for d in dirs]

    def item_name(self, name: str) -> str:
        if not _NAME_RE.fullmatch(name) or name != name.strip():
            raise DatasetError(
                name[:128],
                "item names are 1..128 characters, no control "
                "characters, slashes or surrounding spaces",
            )
        return name

    # videos ------------------------------------------------------------------------------
    def video_item(self, path: Path) -> DatasetItem:
        name = self.item_name(path.stem)
        real = self.inside(path, name)
        if not real.is_file():
            raise DatasetError(name, f"{path.name} is not a file")
        if real.stat().st_size == 0:
            raise DatasetError(name, f"{path.name} is empty")
        info = mp4_video_info(real) if real.suffix.lower() in (".mp4", ".mov") else None
        return DatasetItem(
            name=name, input=real, truth=None, input_frames=info[0] if info else None
        )

    # frames ------------------------------------------------------------------------------
    def numbered_frames(
        self, folder: Path, item: str, exts: tuple[str, ...] = (".png",)
    ) -> list[Path]:
        """Frames ``0.png, 1.png, ...`` of ``folder`` in numeric order, no gaps."""
        where = self.rel(folder)
        found: dict[int, Path] = {}
        suffixes = set()
        for p in _visible(folder):
            if p.is_dir():
                raise DatasetError(item, f"{where}/{p.name} is a folder inside a frame folder")
            if not (p.stem.isdigit() and p.stem.isascii()) or p.suffix.lower() not in exts:
                raise DatasetError(
                    item,
                    f"{where}/{p.name}: frames must be named by their number "
                    f"(0{exts[0]}, 1{exts[0]}, ...)",
                )
            n = int(p.stem)
            if n in found:
                raise DatasetError(
                    item, f"{where}: {found[n].name} and {p.name} are both frame {n}"
                )
            found[n] = self.inside(p, item)
            suffixes.add(p.suffix.lower())
        if not found:
            raise DatasetError(item, f"{where} is empty")
        if len(suffixes) > 1:
            raise DatasetError(item, f"{where} mixes frame formats ({', '.join(sorted(suffixes))})")
        missing = [i for i in range(len(found)) if i not in found]
        if missing:
            raise DatasetError(
                item,
                f"{where}: frames must be numbered 0..{len(found) - 1} without gaps; "
                f"{missing[0]} is missing",
            )
        return [found[i] for i in range(len(found))]

    def frame_sizes(self, frames: list[Path], item: str) -> tuple[int, int]:
        size = None
        for f in frames:
            try:
                this = _png_header(f)
            except ValueError as exc:
                raise DatasetError(item, f"{self.rel(f)}: {exc}") from None
            if size is None:
                size = this
            elif this != size:
                raise DatasetError(
                    item,
                    f"{self.rel(f)} is {this[0]}x{this[1]} but the first frame of its folder "
                    f"is {size[0]}x{size[1]}",
                )
        assert size is not None
        return size

    # consistent4d ------------------------------------------------------------------------
    def read_c4d_cameras(self, path: Path, item: str | None) -> dict[str, Consistent4DCamera]:
        where = self.rel(path)
        real = self.inside(path, item)
        try:
            data = json.loads(real.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatasetError(item, f"{where} is not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise DatasetError(item, f"{where} must be an object of views")
        out = {}
        for view, entry in data.items():
            if view not in EVAL_VIEWS:
                raise DatasetError(
                    item, f"{where}: unknown view {view!r} (the views are {', '.join(EVAL_VIEWS)})"
                )
            if not isinstance(entry, dict):
                raise DatasetError(item, f"{where}: {view} must be an object")
            try:
                out[view] = Consistent4DCamera.model_validate(entry)
            except ValidationError as exc:
                err = exc.errors()[0]
                field = ".".join(str(x) for x in err["loc"]) or "?"
                raise DatasetError(item, f"{where}: {view}.{field}: {err['msg']}") from None
        missing = [v for v in EVAL_VIEWS if v not in out]
        if missing:
            raise DatasetError(item, f"{where} has no camera for {', '.join(missing)}")
        return out

    def c4d_item(
        self, folder: Path, name: str, root_cameras: dict[str, Consistent4DCamera] | None
    ) -> DatasetItem:
        name = self.item_name(name)
        folder = self.inside(folder, name) if folder != self.root else folder
        allowed = {"input", "input.mp4", "cameras.json", *EVAL_VIEWS}
        for p in _visible(folder):
            if p.name not in allowed:
                raise DatasetError(
                    name,
                    f"unexpected {p.name!r} in the object folder (it holds input/ or input.mp4, "
                    "eval_0/ .. eval_3/ and optionally cameras.json)",
                )
            self.inside(p, name)
        frames_dir, video = folder / "input", folder / "input.mp4"
        if frames_dir.exists() and video.exists():
            raise DatasetError(name, "has both input/ and input.mp4; keep one")
        ref = None
        fps = None
        inputs: list[Path] | None = None
        if video.exists():
            if not video.is_file() or video.stat().st_size == 0:
                raise DatasetError(name, "input.mp4 is empty or not a file")
            info = mp4_video_info(video)
            if info is None:
                raise DatasetError(name, "input.mp4 has no readable MP4 video track")
            n_input, fps = info
            input_path = video
        elif frames_dir.is_dir():
            inputs = self.numbered_frames(frames_dir, name, INPUT_IMAGE_EXTS)
            n_input = len(inputs)
            input_path = frames_dir
            if inputs[0].suffix.lower() == ".png":
                w, h = self.frame_sizes(inputs, name)
                ref = ViewSource(
                    name="ref",
                    frames=inputs,
                    azimuth=0.0,
                    elevation=0.0,
                    distance=REFERENCE_DISTANCE,
                    fov=REFERENCE_FOV_DEG,
                    width=w,
                    height=h,
                )
        else:
            raise DatasetError(name, "has no input: neither input/ (frames) nor input.mp4")
        missing = [v for v in EVAL_VIEWS if not (folder / v).is_dir()]
        if missing:
            raise DatasetError(
                name, f"has no {missing[0]}/ (a Consistent4D object has {', '.join(EVAL_VIEWS)})"
            )
        own = folder / "cameras.json"
        if own.exists():
            cams = self.read_c4d_cameras(own, name)
        elif root_cameras is not None:
            cams = root_cameras
        else:
            cams = {
                v: Consistent4DCamera.model_validate(c)
                for v, c in CONSISTENT4D_DEFAULT_CAMERAS.items()
            }
        views = {}
        for v in EVAL_VIEWS:
            frames = self.numbered_frames(folder / v, name)
            if len(frames) != n_input:
                raise DatasetError(
                    name, f"{v} has {len(frames)} frames but the input has {n_input}"
                )
            w, h = self.frame_sizes(frames, name)
            c = cams[v]
            views[v] = ViewSource(
                name=v,
                frames=frames,
                azimuth=c.azimuth,
                elevation=c.elevation,
                distance=c.distance,
                fov=c.fov,
                width=w,
                height=h,
            )
        return DatasetItem(
            name=name,
            input=input_path,
            truth=TruthSource(views=views, ref=ref, fps=fps),
            input_frames=n_input,
            input_files=inputs,
        )

    # synth -------------------------------------------------------------------------------
    def synth_item(self, folder: Path, name: str) -> DatasetItem:
        name = self.item_name(name)
        folder = self.inside(folder, name) if folder != self.root else folder
        cam_path = folder / SYNTH_CAMERAS_FILE
        where = self.rel(cam_path)
        try:
            data = json.loads(self.inside(cam_path, name).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatasetError(name, f"{where} is not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise DatasetError(name, f"{where} must be an object")
        n_frames = data.get("n_frames")
        if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 1:
            raise DatasetError(name, f"{where}: n_frames must be a positive integer")
        fps = data.get("fps")
        if not _number(fps) or not 0 < fps <= 1000:
            raise DatasetError(name, f"{where}: fps must be a number in (0, 1000]")
        cams = data.get("views")
        if not isinstance(cams, dict) or "ref" not in cams or len(cams) < 2:
            raise DatasetError(name, f"{where}: views must hold 'ref' and at least one test view")
        video = folder / "ref.mp4"
        if not video.is_file():
            raise DatasetError(name, "has no ref.mp4")
        self.inside(video, name)
        info = mp4_video_info(video)
        if info is not None and info[0] != n_frames:
            raise DatasetError(
                name, f"ref.mp4 has {info[0]} frames but {where} says n_frames {n_frames}"
            )
        meshes = self.inside(folder / MESHES_FILE, name)
        try:
            with zipfile.ZipFile(meshes) as zf:
                members = set(zf.namelist())
        except (OSError, zipfile.BadZipFile) as exc:
            raise DatasetError(name, f"{MESHES_FILE} is not an npz archive ({exc})") from None
        for key in ("verts.npy", "faces.npy"):
            if key not in members:
                raise DatasetError(name, f"{MESHES_FILE} has no {key[:-4]!r} array")
        views: dict[str, ViewSource] = {}
        ref = None
        for view, entry in cams.items():
            source = self.synth_view(folder, name, where, view, entry, n_frames)
            if view == "ref":
                ref = source
            else:
                views[view] = source
        return DatasetItem(
            name=name,
            input=video,
            truth=TruthSource(
                views=views, ref=ref, meshes=meshes, synth_cameras=cam_path, fps=float(fps)
            ),
            input_frames=n_frames,
        )

    def synth_view(
        self, folder: Path, item: str, where: str, view: str, entry: object, n_frames: int
    ) -> ViewSource:
        if not isinstance(view, str) or not _VIEW_RE.fullmatch(view):
            raise DatasetError(item, f"{where}: bad view name {str(view)[:64]!r}")
        if not isinstance(entry, dict):
            raise DatasetError(item, f"{where}: views.{view} must be an object")
        values = {}
        for key in ("azimuth_deg", "elevation_deg", "distance", "fov_y_deg"):
            if not _number(entry.get(key)):
                raise DatasetError(item, f"{where}: views.{view}.{key} must be a number")
            values[key] = float(entry[key])
        for key in ("width", "height"):
            v = entry.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 65536:
                raise DatasetError(item, f"{where}: views.{view}.{key} must be a positive integer")
        if not -360 <= values["azimuth_deg"] <= 360:
            raise DatasetError(item, f"{where}: views.{view}.azimuth_deg must be in [-360, 360]")
        if not -90 < values["elevation_deg"] < 90:
            raise DatasetError(item, f"{where}: views.{view}.elevation_deg must be in (-90, 90)")
        if not 0 < values["distance"] <= 1000:
            raise DatasetError(item, f"{where}: views.{view}.distance must be in (0, 1000]")
        if not 0 < values["fov_y_deg"] < 180:
            raise DatasetError(item, f"{where}: views.{view}.fov_y_deg must be in (0, 180)")
        sub = entry.get("folder", "ref_rgba" if view == "ref" else f"views/{view}")
        parts = PurePosixPath(sub).parts if isinstance(sub, str) else ()
        if not parts or ".." in parts or sub.startswith("/") or "\\" in sub:
            raise DatasetError(item, f"{where}: views.{view}.folder must be a relative path")
        vdir = folder.joinpath(*parts)
        if not vdir.is_dir():
            raise DatasetError(item, f"has no {self.rel(vdir)}/ (view {view})")
        self.inside(vdir, item)
        frames: dict[int, Path] = {}
        for p in _visible(vdir):
            m = _SYNTH_FRAME_RE.fullmatch(p.name)
            if m is None:
                raise DatasetError(
                    item, f"{self.rel(p)}: frames must be named frame_0000.png, frame_0001.png, ..."
                )
            frames[int(m.group(1))] = self.inside(p, item)
        if sorted(frames) != list(range(n_frames)):
            raise DatasetError(
                item,
                f"{self.rel(vdir)} has {len(frames)} frames but {where} says n_frames {n_frames}"
                if len(frames) != n_frames
                else f"{self.rel(vdir)}: frames must be numbered 0..{n_frames - 1}",
            )
        ordered = [frames[i] for i in range(n_frames)]
        w, h = self.frame_sizes(ordered, item)
        if (w, h) != (entry["width"], entry["height"]):
            raise DatasetError(
                item,
                f"{self.rel(vdir)} frames are {w}x{h} but {where} says "
                f"{entry['width']}x{entry['height']}",
            )
        return ViewSource(
            name=view,
            frames=ordered,
            azimuth=values["azimuth_deg"],
            elevation=values["elevation_deg"],
            distance=values["distance"],
            fov=values["fov_y_deg"],
            width=w,
            height=h,
        )


def _number(x: object) -> TypeGuard[float]:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _is_synth(folder: Path) -> bool:
    return (folder / SYNTH_CAMERAS_FILE).is_file() and (folder / MESHES_FILE).is_file()


def _is_c4d(folder: Path) -> bool:
    return (
        (folder / "input").exists()
        or (folder / "input.mp4").exists()
        or any(p.name.startswith("eval_") for p in folder.iterdir())
    )


# --- placing ---------------------------------------------------------------------------


def _place_view(view: ViewSource, dest: Path, rel: str) -> dict:
    folder = dest / rel
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("frame_*.png"):  # of an earlier placement
        old.unlink()
    names = []
    for i, src in enumerate(view.frames):
        name = f"frame_{i:04d}.png"
        _link_or_copy(src, folder / name)
        names.append(name)
    return {
        "folder": rel,
        "azimuth": view.azimuth,
        "elevation": view.elevation,
        "distance": view.distance,
        "fov": view.fov,
        "width": view.width,
        "height": view.height,
        "frames": names,
    }


def _link_or_copy(src: Path, dst: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:  # another file system, or links not allowed
        shutil.copyfile(src, dst)


def _write_json(path: Path, obj: object) -> None:
    tmp = path.with_name(f"{path.stem}.partial{path.suffix}")
    with tmp.open("w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=1)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
