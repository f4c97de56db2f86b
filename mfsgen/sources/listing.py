"""Ingest: list the input images of a manifest, decode them to 8-bit RGB and resize them.

Listing is stable (manifest order, then sorted paths), removes duplicates, and keeps every path
relative to its root. An absolute entry of a list (what ``find /data -name '*.jpg'`` writes) is
its own root when it lies outside the list's: its root is its folder and its source its file name.
A relative path that escapes its root, does not exist, is a folder or a symbolic link
loop is not dropped: it becomes an input with an error code (``list.escapes_root``,
``list.missing``, ``list.is_folder``, ``list.symlink_loop``, ``list.not_a_file``) and detail, so
that the run records a failure row for it. So does a name that is not valid UTF-8 (a file name's
raw bytes, or a list's; ``list.bad_name``, the name shown with its bytes escaped: the index and
every record of a run are UTF-8) or that holds a NUL (a list's; ``list.bad_name`` too), and an
empty entry of a CSV or parquet list (``list.empty_path``).
Folders are walked for the image extensions; a link there that leads nowhere (loop, missing
target) is listed too, as in a list file. A walk passes over hidden names (`is_hidden`: macOS's
``._IMG_1.jpg`` AppleDouble files, which hold no image, ``__MACOSX/``, ``.thumbnails/``, a Synology
NAS's ``@eaDir/``): a folder copied from a Mac would otherwise give a failure row for every photo,
and one on a NAS a thumbnail sample for every photo.

Folders and list files may be URLs (``s3://bucket/photos/``, read with the run's
`mfsgen.common.storage.Storage`). A remote folder is listed once; entries of a remote list are not
checked one by one (that would be one request per image): a missing one fails when it is read,
with ``read.missing``. A remote list's URL entry of another scheme (a ``file://`` entry of an
``s3://`` list) is ``list.missing``: a list names images on its own storage only.
"""

from __future__ import annotations

import csv
import errno
import fnmatch
import io
import os
import posixpath
import re
import stat
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from mfsgen.common import storage
from mfsgen.common.confined import kind
from mfsgen.common.parquet_size import check_decoded_size
from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.sources.recipes import RECIPES, RecipeError

# GIF: OpenCV and Pillow read it; an animation gives its first frame (mfsgen.images.decode).
# .jfif, .jpe and .jif are JPEG too (what Windows browsers save web JPEGs as)
IMAGE_EXTENSIONS: tuple[str, ...] = (".jpg", ".jpeg", ".jfif", ".jpe", ".jif", ".png", ".bmp", ".tif", ".tiff", ".webp")
IMAGE_EXTENSIONS += (".gif", ".ppm", ".pgm", ".pbm", ".pnm")
# Spellings of one format's extension: a glob naming one of them leaves the others out.
SAME_FORMAT_EXTENSIONS: tuple[tuple[str, ...], ...] = ((".jpg", ".jpeg", ".jfif", ".jpe", ".jif"), (".tif", ".tiff"))
LIST_SUFFIXES = (".txt", ".csv", ".parquet")
# Phone, camera and web image formats a folder is not walked for (mfsgen does not promise to
# decode them): `mfsgen validate` counts them, so that a folder of iPhone photos (.heic) beside
# JPEGs does not lose them unsaid.
UNLISTED_IMAGE_EXTENSIONS: tuple[str, ...] = (".heic", ".heif", ".avif", ".jxl", ".jp2", ".j2k", ".tga", ".psd")
UNLISTED_IMAGE_EXTENSIONS += (".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2")


# Folders of other programs' metadata, never the user's images: a Mac zip's (``__MACOSX``) and a
# Synology NAS's (``@eaDir``, which holds a SYNOFILE_THUMB_*.jpg thumbnail set for every photo).
METADATA_FOLDERS = ("__MACOSX", "@eaDir")


def is_hidden(relative: str) -> bool:
    """Whether a file at ``relative`` (its '/'-separated path inside a walked folder) is passed
    over: a part of it starts with '.' (``._IMG_1.jpg``, ``.thumbnails/``) or is one of
    `METADATA_FOLDERS`. Text, not a PurePath: a walk tests every file (600,000 relative_to
    calls: 4 s)."""
    if relative.startswith(".") or "/." in relative:
        return True
    return any(name in relative and name in relative.split("/") for name in METADATA_FOLDERS)


def visible(folder: Path, files: Iterable[Path]) -> list[Path]:
    """The ``files`` below ``folder`` that are not hidden (`is_hidden`) inside it."""
    start = len(str(folder).rstrip("/")) + 1
    return [f for f in files if not is_hidden(str(f)[start:])]


class IngestError(ValueError):
    """An input list or folder that cannot be read at all (a run-level error)."""


@dataclass(frozen=True)
class InputImage:
    """One input image of the run, in its stable position."""

    index: int
    root: str
    source: str  # path relative to root, '/'-separated
    dataset: str
    error: str | None = None  # detail, set when the listing itself already rules the image out
    error_code: str | None = None  # its reason code, e.g. ``list.missing``

    @property
    def path(self) -> str:
        """The image's location: a local path or a URL."""
        return storage.join(self.root, self.source)


def _problem(path: Path) -> tuple[str, str] | None:
    """(code, detail) when `path` cannot be read as an image file, else None."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        return "list.missing", "file not found"
    except OSError as error:
        if error.errno == errno.ELOOP:
            return "list.symlink_loop", "symbolic link loop (too many levels of symbolic links)"
        if error.errno == errno.ENAMETOOLONG:
            longest = max(len(os.fsencode(part)) for part in path.parts)
            return "list.bad_name", (
                f"name too long for the file system ({len(os.fsencode(path))} bytes, its longest part {longest}; "
                "Linux allows 255 bytes a name and 4096 a path): no such file can exist"
            )
        return "list.missing", f"cannot be read: {error.strerror or error}"
    if stat.S_ISDIR(mode):
        return "list.is_folder", "is a folder, not an image file"
    if not stat.S_ISREG(mode):
        # reading a FIFO or device would block or never end
        return "list.not_a_file", "not a regular file (a pipe, socket or device)"
    return None


def _list_entries(source: Mapping[str, Any]) -> tuple[Path, list[str]]:
    """The root and the raw entries (relative or absolute path strings) of one manifest input.

    Roots are made absolute (relative ones are taken from the current folder), so that workers on
    other machines or in other folders resolve the same files.
    """
    path = storage.local_path(source["path"]).absolute()
    if "recipe" in source:
        try:
            files = RECIPES[source["recipe"]].list_images(path, source.get("options", {}))
        except RecipeError as error:
            raise IngestError(str(error)) from error
        return path, [str(f) for f in files]
    if path.is_dir():
        return path, sorted(str(f) for f in visible(path, _walk(path, source.get("glob"))))
    if path.exists() and not path.is_file():  # a FIFO or a device (a link to one) is there
        raise IngestError(f"input {path}: is {kind(path.stat().st_mode)}, not a folder or a list file")
    if not path.is_file():
        relative = "" if Path(source["path"]).is_absolute() else f" (relative paths start at the current folder, {Path.cwd()})"
        raise IngestError(f"input {path}: no such folder or list file{relative}{pattern_hint(str(source['path']))}")
    root = Path(source.get("root", path.parent)).absolute()
    suffix = path.suffix.lower()
    column = source.get("column", "path")
    # undecodable bytes are kept (surrogate escapes) to become list.bad_name rows, as file names do
    if suffix == ".txt":
        entries = _text_entries(path.read_text(encoding="utf-8-sig", errors="surrogateescape"))
    elif suffix == ".csv":
        # utf-8-sig: spreadsheet programs start CSVs with a byte-order mark
        with open(path, newline="", encoding="utf-8-sig", errors="surrogateescape") as handle:
            entries = _csv_entries(handle, path, column)
    elif suffix == ".parquet":
        with pa.OSFile(str(path)) as source:
            entries = _parquet_entries(_bounded_table(source, path), path, column)
    else:
        raise IngestError(f"input {path}: a list must be .txt, .csv or .parquet, or a folder")
    return root, entries


def pattern_hint(path: str) -> str:
    """For an input ``path`` that names nothing: how to write the glob pattern it holds
    (``photos/*.jpg``: ``path: photos``, ``glob: '*.jpg'``) as "; ...", else ""."""
    parts = PurePosixPath(path).parts
    at = next((i for i, part in enumerate(parts) if any(c in part for c in "*?[")), None)
    if at is None:
        return ""
    folder = PurePosixPath(*parts[:at]) if at else PurePosixPath(".")
    return f"; a path names a folder or a list, not a pattern: write `path: {folder}` and `glob: '{'/'.join(parts[at:])}'`"


def _walk(folder: Path, pattern: str | None) -> list[Path]:
    """The files below ``folder`` that ``pattern`` matches (None: the image extensions), hidden ones too."""
    if pattern is None:
        return [p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS and not p.is_dir()]
    return [p for p in folder.rglob(pattern) if not p.is_dir()]


def hidden_files(source: Mapping[str, Any]) -> int:
    """How many files a local folder input's walk passes over as hidden (`is_hidden`) that it would
    list otherwise; 0 for lists, recipes and URLs."""
    path = source["path"]
    if "recipe" in source or not storage.is_local(path) or not storage.local_path(path).is_dir():
        return 0
    folder = storage.local_path(path).absolute()
    files = _walk(folder, source.get("glob"))
    return len(files) - len(visible(folder, files))


def _visible_files(path: str) -> list[Path]:
    """Every file below the local folder ``path``, of any extension, but the hidden ones a walk
    passes over (`visible`)."""
    folder = storage.local_path(path).absolute()  # absolute: `visible` cuts its text off each path
    return [p for p in visible(folder, folder.rglob("*")) if not p.is_dir()]


def unlisted_files(source: Mapping[str, Any]) -> Counter[str]:
    """Files of a local folder input without a glob in `UNLISTED_IMAGE_EXTENSIONS`, by extension
    (lower case): images of the collection the run will not see."""
    path = source["path"]
    if "glob" in source or "recipe" in source or not storage.is_local(path) or not storage.local_path(path).is_dir():
        return Counter()
    suffixes = (p.suffix.lower() for p in _visible_files(path))
    return Counter(suffix for suffix in suffixes if suffix in UNLISTED_IMAGE_EXTENSIONS)


def linked_folders(source: Mapping[str, Any]) -> list[str]:
    """The symbolic links to folders below a local folder input, relative to it: its walk does
    not follow them (what they lead to may lie anywhere), so a folder of links to datasets on
    another disk lists none of their images; [] for lists, recipes and URLs."""
    path = source["path"]
    if "recipe" in source or not storage.is_local(path) or not storage.local_path(path).is_dir():
        return []
    folder = storage.local_path(path).absolute()
    return sorted(p.relative_to(folder).as_posix() for p in visible(folder, folder.rglob("*")) if p.is_symlink() and p.is_dir())


def glob_misses(source: Mapping[str, Any]) -> tuple[int, Counter[str]]:
    """What the glob of a local folder input (a name pattern, as ``*.jpg`` or ``**/*.jpg``) leaves
    out of its files, in one walk: how many match it when letter case is ignored but not as written
    (``IMG_0001.JPG`` for ``*.jpg``), and, by extension (lower case), those its extension leaves out
    for being spelt otherwise (`SAME_FORMAT_EXTENSIONS`: ``b.jpeg`` for ``*.jpg``)."""
    names, pattern = _glob_names(source)
    case_only = sum(fnmatch.fnmatch(name.lower(), pattern.lower()) and not fnmatch.fnmatchcase(name, pattern) for name in names)
    stem, dot, extension = pattern.lower().rpartition(".")
    group = next((group for group in SAME_FORMAT_EXTENSIONS if f".{extension}" in group), ())
    others = [f"{stem}{other}" for other in group if other != f".{extension}"] if dot else []
    lowered = (name.lower() for name in names)
    spelt = Counter(Path(name).suffix for name in lowered if any(fnmatch.fnmatchcase(name, other) for other in others))
    return case_only, spelt


def _glob_names(source: Mapping[str, Any]) -> tuple[list[str], str]:
    """(the names of a local folder input's visible files, its glob's name pattern) where the
    glob is one (``*.jpg`` or ``**/*.jpg``, which walks as ``*.jpg`` does); ([], "") otherwise."""
    pattern, path = source.get("glob"), source["path"]
    if pattern is None or not storage.is_local(path) or not storage.local_path(path).is_dir():
        return [], ""
    *folders, pattern = pattern.split("/")
    if any(folder != "**" for folder in folders):  # other folders are not compared
        return [], ""
    return [p.name for p in _visible_files(path)], pattern


def _text_entries(text: str) -> list[str]:
    lines = text.splitlines()
    return [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]


def _csv_entries(handle: Any, path: Any, column: str) -> list[str]:
    reader = csv.DictReader(handle)
    if column not in (reader.fieldnames or []):
        raise IngestError(f"input {path}: no column {column!r} (columns: {reader.fieldnames}){_column_hint(reader.fieldnames)}")
    return [row[column] or "" for row in reader]  # a short row has None: an empty entry


def _column_hint(names: Sequence[str] | None) -> str:
    """What to do about a CSV list without the column asked for, given its header's ``names``."""
    if names is not None and len(names) == 1 and (separator := next((c for c in ";\t|" if c in names[0]), None)):
        return f": its header is one column, split by {separator!r}: a .csv list is read comma-separated"
    return ": set the input's `column` to the one that holds the paths" if names else ""


def _bounded_table(source: pa.NativeFile, path: Any) -> pa.Table:
    """A parquet list's table; IngestError for one that would decode to far more than its size."""
    try:
        check_decoded_size(source, pq.ParquetFile(source), f"input {path}")
    except ValueError as error:
        raise IngestError(str(error)) from error
    return pq.read_table(source)


def _parquet_entries(table: pa.Table, path: Any, column: str) -> list[str]:
    """A parquet list's entries: a text column's values, or a binary one's bytes (undecodable ones
    kept, as a text list's, to become list.bad_name rows); IngestError for a column of other
    values (a number or a list per row, whose text would be failure rows of files not found)."""
    if column not in table.column_names:
        raise IngestError(f"input {path}: no column {column!r} (columns: {table.column_names}){_column_hint(table.column_names)}")
    values = table.column(column)
    # told apart by their Python values, not their Arrow types: text, large text, views and
    # dictionaries of each (pyarrow before 16, which pyproject allows, has no is_string_view)
    entries = values.to_pylist()
    if any(not isinstance(v, (str, bytes)) for v in entries if v is not None):
        raise IngestError(f"input {path}: column {column!r} holds {values.type} values, not paths (text, one path per row)")
    return ["" if v is None else v.decode("utf-8", "surrogateescape") if isinstance(v, bytes) else v for v in entries]


def _list_remote(source: Mapping[str, Any], store: Storage) -> tuple[str, list[str]]:
    """`_list_entries` for a URL: the root URL and the entries (URLs or relative paths)."""
    url = storage.absolute(source["path"])
    if "recipe" in source:
        raise IngestError(f"input {url}: recipes read local folders; list the images in a .txt/.csv/.parquet or use a folder")
    if store.is_dir(url):
        files = [f for f in store.list_files(url) if not is_hidden(storage.relative_to(f, url) or f)]
        pattern = source.get("glob")
        if pattern is None:
            files = [f for f in files if PurePosixPath(f).suffix.lower() in IMAGE_EXTENSIONS]
        else:
            # right-anchored, as Path.rglob(pattern) matches locally
            inside = [(f, storage.relative_to(f, url)) for f in files]  # every listed file is inside url
            files = [f for f, relative in inside if relative is not None and PurePosixPath(relative).match(pattern)]
        return url, files
    if not store.is_file(url):
        raise IngestError(f"input {url}: no such folder or list file")
    root = storage.absolute(source.get("root", posixpath.dirname(url)))
    suffix = PurePosixPath(url).suffix.lower()
    if suffix not in LIST_SUFFIXES:
        raise IngestError(f"input {url}: a list must be .txt, .csv or .parquet, or a folder")
    data = store.read_bytes(url)
    column = source.get("column", "path")
    if suffix == ".txt":
        return root, _text_entries(data.decode("utf-8-sig", errors="surrogateescape"))
    if suffix == ".csv":
        return root, _csv_entries(io.StringIO(data.decode("utf-8-sig", errors="surrogateescape"), newline=""), url, column)
    return root, _parquet_entries(_bounded_table(pa.BufferReader(data), url), url, column)


def _remote_inputs(source: Mapping[str, Any], first: int, seen: set[str], store: Storage) -> list[InputImage]:
    """The images of a remote source, numbered from ``first``; ``seen`` holds URLs listed so far."""
    root, entries = _list_remote(source, store)
    dataset = dataset_name(source)
    protocol = root.split("://", 1)[0]
    own = storage.absolute(source["path"]).split("://", 1)[0]  # the list's, which its root may not share
    images: list[InputImage] = []
    for entry in entries:
        bad = _bad_entry(entry)
        if bad is not None:
            images.append(InputImage(first + len(images), root, bad[0], dataset, bad[2], bad[1]))
            continue
        absolute = "://" in entry or entry.startswith("/")
        foreign = _foreign_scheme(entry, own)
        if foreign is not None:
            images.append(InputImage(first + len(images), root, entry, dataset, foreign, "list.missing"))
            continue
        if "://" in entry:
            url = entry
        elif entry.startswith("/"):
            url = f"{protocol}://{entry.lstrip('/')}"
        else:
            url = storage.join(root, entry)
        scheme, _, rest = url.partition("://")
        url = f"{scheme}://{posixpath.normpath(rest)}"
        if url in seen:
            continue
        seen.add(url)
        relative = storage.relative_to(url, root)
        if relative is not None:
            images.append(InputImage(first + len(images), root, relative, dataset))
        elif not absolute:
            detail = f"path {entry!r} escapes its root {root}"
            images.append(InputImage(first + len(images), root, entry, dataset, detail, "list.escapes_root"))
        else:  # an absolute entry is its own root
            images.append(InputImage(first + len(images), posixpath.dirname(url), posixpath.basename(url), dataset))
    return images


def _foreign_scheme(entry: str, protocol: str) -> str | None:
    """Why a remote list's URL entry of another scheme than its list's names no image, else None:
    the list's owner would choose what the run reads (``file:///home/...``: a local file) and
    where (the output-overlap check sees the manifest's locations, not the list's entries)."""
    scheme = entry.partition("://")[0] if "://" in entry else None
    if scheme is None or scheme.lower() == protocol.lower():
        return None
    return (
        f"URL {entry!r} is not a {protocol}:// URL: a {protocol}:// list's entries are paths or URLs "
        f"on its own storage (list other stores' images in a list of their own)"
    )


def _bad_entry(entry: str) -> tuple[str, str, str] | None:
    """(shown name, code, detail) for an entry no image can have: empty, not valid UTF-8 (its
    undecodable bytes arrive as surrogate escapes, shown as ``\\xNN``), or holding a NUL
    character (no file name can: the system calls end a path there); else None."""
    if not entry.strip():
        return "", "list.empty_path", "empty path in the input list"
    try:
        entry.encode("utf-8")
    except UnicodeEncodeError:
        shown = entry.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
        return shown, "list.bad_name", f"name {shown!r} is not valid UTF-8 (undecodable bytes shown escaped)"
    if "\0" in entry:
        shown = entry.replace("\0", "\\x00")
        return shown, "list.bad_name", f"name {shown!r} holds a NUL character, which no file name can"
    return None


def dataset_name(source: Mapping[str, Any]) -> str:
    """The dataset an input source's images belong to: its ``name``, else its recipe, else the
    folder or list file name."""
    return source.get("name") or source.get("recipe") or Path(source["path"]).stem


def _local_image(
    entry: str, resolved: Path, root: Path, real_root: Path, from_list: bool
) -> tuple[Path, str, str | None, str | None]:
    """(root, source, code, detail) of one listed local path ``entry`` (absolute, or relative to
    ``root``; ``resolved``: its real path); an absolute entry of a list (``from_list``) outside the
    root is its own root."""
    path = Path(entry) if Path(entry).is_absolute() else root / entry
    if resolved.is_relative_to(real_root):
        problem = _problem(path)
        # a broken link is named by itself, not by the target it lacks
        named = Path(os.path.relpath(path, root)) if problem else resolved.relative_to(real_root)
        return root, named.as_posix(), *(problem or (None, None))
    if from_list and Path(entry).is_absolute():
        own = Path(os.path.normpath(entry))
        return own.parent, own.name, *(_problem(path) or (None, None))
    if path.is_symlink():
        # the link is named by itself: in a folder, `entry` is its absolute path, seemingly inside
        link = Path(os.path.relpath(path, root)).as_posix()
        # a link to nothing is missing (as inside the root), wherever it pointed
        problem = _problem(path) or (
            "list.escapes_root",
            f"link {link!r} leads to {resolved}, outside its root {root} (list absolute paths in a .txt to follow it)",
        )
        return root, link, *problem
    return root, entry, "list.escapes_root", f"path {entry!r} escapes its root {root}"


_URL = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*://")


def _missing_hint(entry: str) -> str:
    """Why a local list's entry names no file, when it is written as another system or tool writes
    paths ("; ..."), else "": a URL, a ``~``, quotes, Windows' backslashes."""
    if _URL.match(entry):
        return "; it is a URL: a local list's entries are paths on this machine (download the images, list their files)"
    if entry.startswith("~"):
        return "; '~' is not expanded in a list: write the path from / (or relative to the list's root)"
    if len(entry) > 1 and entry[0] == entry[-1] and entry[0] in "\"'":
        return "; the entry is in quotes, which are part of a list's names: write it without them"
    if "\\" in entry:
        return "; '\\' is no folder separator here (a Windows path?): write folders with '/'"
    return ""


def _where_looked(entry: str, root: Path) -> str:
    """Where a local list's relative entry was looked for (" at ..."), else ""."""
    return "" if os.path.isabs(entry) else f" at {root / entry} (a list's relative entries start at its root)"


def list_inputs(sources: Sequence[Mapping[str, Any]], *, store: Storage = DEFAULT) -> list[InputImage]:
    """All input images of a manifest's ``inputs``, in stable order, duplicates removed; remote
    sources are read with ``store`` (the run's storage options).

    Raises IngestError when a source cannot be listed at all.
    """
    images: list[InputImage] = []
    seen: set[Path] = set()
    seen_urls: set[str] = set()
    for source in sources:
        if not storage.is_local(source["path"]):
            images += _remote_inputs(source, len(images), seen_urls, store)
            continue
        root, entries = _list_entries(source)
        from_list = "recipe" not in source and not storage.local_path(source["path"]).is_dir()
        real_root = Path(os.path.realpath(root))
        dataset = dataset_name(source)
        for entry in entries:
            # a bad absolute entry is shown relative to its root: relpath only then (for every
            # entry it cost a tenth of listing a list of 600,000 paths)
            bad = _bad_entry(entry)
            if bad is not None and os.path.isabs(entry):
                bad = _bad_entry(os.path.relpath(entry, root))
            if bad is not None:
                images.append(InputImage(len(images), str(root), bad[0], dataset, bad[2], bad[1]))
                continue
            # realpath, unlike Path.resolve, stops at a symbolic link loop instead of raising
            resolved = Path(os.path.realpath(root / entry))  # an absolute entry replaces the root
            if resolved in seen:
                continue
            seen.add(resolved)
            image_root, relative, code, detail = _local_image(entry, resolved, root, real_root, from_list)
            if code == "list.missing" and from_list:
                detail = f"{detail}{_missing_hint(entry) or _where_looked(entry, root)}"
                relative = entry if _URL.match(entry) else relative  # as written, not with its '//' made '/'
            images.append(InputImage(len(images), str(image_root), relative, dataset, detail, code))
    return images


def list_folders(source: Mapping[str, Any]) -> list[Path]:
    """The real folders that hold the entries of a local list file (distinct, sorted): where the
    images it would read are (not those of relative entries that climb out of the root). Reads
    only the list."""
    root, entries = _list_entries(source)
    kept = [e for e in entries if _bad_entry(e) is None and (os.path.isabs(e) or not os.path.normpath(e).startswith(".."))]
    folders = {os.path.dirname(os.path.join(root, entry)) for entry in kept}  # an absolute entry replaces the root
    return sorted({Path(os.path.realpath(folder)) for folder in folders})
