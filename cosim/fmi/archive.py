"""Defensive opening of FMU archives (FMUs are untrusted input).

An FMU is a zip file.  Before anything is written to disk every entry is checked: no
absolute paths, no ``..`` components, no drive letters, no symbolic links, no duplicate or
encrypted entries, no unknown compression method, no entry or total size beyond the limits
(zip bombs: declared sizes and compression ratio; the reader never yields more than the
declared size), and the archive must hold a ``modelDescription.xml``.

The model description is read with a hardened XML parser (no DTD, no entity resolution, no
network, no huge trees) and refused if it declares a DOCTYPE or entities (billion laughs,
external entities), before fmpy parses it.  :func:`check_binary` makes sure the archive has a
binary for this platform before anything is instantiated.

Extraction goes into a private temporary folder (mode 0700) that the caller owns and removes;
a failed extraction removes it itself.  Every problem is an :class:`InputError` naming the FMU.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import stat
import tempfile
import zipfile
import zlib
from pathlib import Path, PurePosixPath

from cosim.errors import InputError

MAX_ENTRY_BYTES = 512 * 1024 * 1024
MAX_TOTAL_BYTES = 2 * 1024 * 1024 * 1024
MAX_ENTRIES = 20000
MAX_RATIO = 200.0  # uncompressed / compressed, per entry above 1 MiB and for the whole archive above 16 MiB
RATIO_FLOOR_BYTES = 16 * 1024 * 1024  # below this an archive may expand as it likes (a few sparse tables)
MAX_XML_BYTES = 64 * 1024 * 1024
MAX_NAME_CHARS = 1024
COMPRESSIONS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflate", zipfile.ZIP_BZIP2: "bzip2",
                zipfile.ZIP_LZMA: "lzma"}
_DTD = re.compile(rb"<!\s*(DOCTYPE|ENTITY)", re.I)


def file_sha256(path: str | Path) -> str | None:
    """SHA-256 (hex) of a file, e.g. an FMU archive (recorded with each result); None if it cannot be read."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return None
    return h.hexdigest()


def check_archive(fmu: Path) -> list[zipfile.ZipInfo]:
    """Validate the archive's table of contents; return its entries or raise InputError."""
    fmu = Path(fmu)
    name = str(fmu)
    try:
        is_file = fmu.is_file()
    except (OSError, ValueError):
        is_file = False
    if not is_file:
        raise InputError("FMU file not found", file=name)
    try:
        with zipfile.ZipFile(fmu) as zf:
            infos = zf.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError) as exc:
        raise InputError(f"not an FMU (zip) archive: {exc}", file=name) from None
    if len(infos) > MAX_ENTRIES:
        raise InputError(f"archive has {len(infos)} entries (limit {MAX_ENTRIES})", file=name)
    total = packed = 0
    names: set[str] = set()
    for info in infos:
        entry = info.filename
        if len(entry) > MAX_NAME_CHARS or "\x00" in entry:
            raise InputError(f"archive entry {entry[:80]!r} has an invalid name", file=name)
        p = PurePosixPath(entry.replace("\\", "/"))
        if entry.startswith(("/", "\\")) or p.is_absolute() or (len(entry) > 1 and entry[1] == ":"):
            raise InputError(f"archive entry {entry!r} has an absolute path", file=name)
        if ".." in p.parts:
            raise InputError(f"archive entry {entry!r} leaves the extraction folder (path traversal)",
                             file=name)
        mode = info.external_attr >> 16
        if stat.S_ISLNK(mode):
            raise InputError(f"archive entry {entry!r} is a symbolic link", file=name)
        if mode and stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
            raise InputError(f"archive entry {entry!r} is not a regular file or folder", file=name)
        if info.flag_bits & 0x1:
            raise InputError(f"archive entry {entry!r} is encrypted", file=name)
        if info.compress_type not in COMPRESSIONS:
            raise InputError(f"archive entry {entry!r} uses unsupported compression method "
                             f"{info.compress_type}", file=name)
        if info.file_size > MAX_ENTRY_BYTES:
            raise InputError(f"archive entry {entry!r} expands to {info.file_size} bytes "
                             f"(limit {MAX_ENTRY_BYTES})", file=name)
        if info.file_size > (1 << 20) and info.file_size > MAX_RATIO * max(info.compress_size, 1):
            raise InputError(f"archive entry {entry!r} has compression ratio "
                             f"{info.file_size / max(info.compress_size, 1):.0f} (zip bomb?)", file=name)
        key = str(p).rstrip("/")
        if key in names and not info.is_dir():
            raise InputError(f"archive entry {entry!r} appears twice", file=name)
        total += info.file_size
        packed += info.compress_size
        names.add(key)
    if total > MAX_TOTAL_BYTES:
        raise InputError(f"archive expands to {total} bytes (limit {MAX_TOTAL_BYTES})", file=name)
    check_expansion(total, packed, name)
    if "modelDescription.xml" not in names:
        raise InputError("archive has no modelDescription.xml", file=name)
    return infos


def read_model_description_xml(fmu: Path, infos: list[zipfile.ZipInfo] | None = None) -> bytes:
    """The bytes of ``modelDescription.xml``, checked with a hardened parser.

    Refused: more than :data:`MAX_XML_BYTES`, a DOCTYPE or ENTITY declaration (entity
    expansion, external entities), XML that is not well-formed.  Returns the raw bytes.
    ``infos``: the entries :func:`check_archive` returned (checked again if not given).
    """
    from lxml import etree

    fmu = Path(fmu)
    name = str(fmu)
    infos = check_archive(fmu) if infos is None else infos
    info = next(i for i in infos if str(PurePosixPath(i.filename.replace("\\", "/"))) == "modelDescription.xml")
    if info.file_size > MAX_XML_BYTES:
        raise InputError(f"modelDescription.xml has {info.file_size} bytes (limit {MAX_XML_BYTES})", file=name)
    try:
        with zipfile.ZipFile(fmu) as zf, zf.open(info) as fh:
            data = fh.read(MAX_XML_BYTES + 1)
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error, RuntimeError, NotImplementedError) as exc:
        raise InputError(f"cannot read modelDescription.xml: {exc}", file=name) from None
    if _DTD.search(data[:1 << 20]):
        raise InputError("modelDescription.xml declares a DOCTYPE or ENTITY (entity expansion and external "
                         "entities are not allowed)", file=name)
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False, load_dtd=False,
                             dtd_validation=False, remove_comments=True)
    try:
        root = etree.fromstring(data, parser)
    except etree.XMLSyntaxError as exc:
        msg = " ".join(str(exc).split())
        raise InputError(f"malformed modelDescription.xml: {msg}", file=name) from None
    except ValueError as exc:  # e.g. an encoding lxml cannot handle
        raise InputError(f"malformed modelDescription.xml: {exc}", file=name) from None
    doc = root.getroottree().docinfo
    if doc.doctype or doc.internalDTD is not None:
        raise InputError("modelDescription.xml declares a DOCTYPE or ENTITY (entity expansion and external "
                         "entities are not allowed)", file=name)
    if root.tag != "fmiModelDescription":
        raise InputError(f"modelDescription.xml: root element is <{root.tag}>, expected <fmiModelDescription>",
                         file=name)
    return data


def binary_path(fmi_version: str, model_identifier: str) -> str:
    """Archive path of the shared library this platform loads for ``model_identifier``."""
    import fmpy

    if fmi_version.startswith("3"):
        return f"binaries/{fmpy.platform_tuple}/{model_identifier}{fmpy.sharedLibraryExtension}"
    return f"binaries/{fmpy.platform}/{model_identifier}{fmpy.sharedLibraryExtension}"


def check_expansion(total: int, packed: int, name: str) -> None:
    """Refuse an archive whose entries together expand more than :data:`MAX_RATIO` times beyond
    :data:`RATIO_FLOOR_BYTES`: many small entries each under the per-entry check (2,000 entries of
    1 MiB of zeros, 2 GB from 2 MB) are a zip bomb as much as one large entry."""
    if total > RATIO_FLOOR_BYTES and total > MAX_RATIO * max(packed, 1):
        raise InputError(f"archive expands {total / max(packed, 1):.0f} times ({packed} bytes to {total}; limit "
                         f"{MAX_RATIO:.0f} beyond {RATIO_FLOOR_BYTES >> 20} MiB): zip bomb?", file=name)


def check_binary(fmu: Path, fmi_version: str, model_identifier: str,
                 infos: list[zipfile.ZipInfo] | None = None) -> None:
    """Raise InputError unless the archive holds a binary for this platform."""
    fmu = Path(fmu)
    if not model_identifier or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", model_identifier):
        raise InputError(f"modelIdentifier {model_identifier!r} is not a valid identifier", file=str(fmu))
    wanted = binary_path(fmi_version, model_identifier)
    names = {str(PurePosixPath(i.filename.replace("\\", "/"))) for i in (check_archive(fmu) if infos is None
                                                                           else infos)}
    if wanted not in names:
        have = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
        found = f"binaries for {', '.join(have)} only" if have else "no binaries"
        raise InputError(f"no binary for this platform: {wanted} missing ({found})", file=str(fmu))


def safe_extract(fmu: Path) -> Path:
    """Check ``fmu`` and extract it into a new private temporary folder; return the folder.

    On any problem the folder is removed and an InputError naming the FMU is raised."""
    fmu = Path(fmu)
    infos = check_archive(fmu)
    target = Path(tempfile.mkdtemp(prefix="cosim_fmu_"))
    try:
        _extract(fmu, infos, target)
    except InputError:
        shutil.rmtree(target, ignore_errors=True)
        raise
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error, RuntimeError, NotImplementedError,
            ValueError) as exc:
        shutil.rmtree(target, ignore_errors=True)
        raise InputError(f"cannot extract: {' '.join(str(exc).split())}", file=str(fmu)) from None
    except BaseException:
        shutil.rmtree(target, ignore_errors=True)
        raise
    return target


def _extract(fmu: Path, infos: list[zipfile.ZipInfo], target: Path) -> None:
    root = target.resolve()
    written = 0
    with zipfile.ZipFile(fmu) as zf:
        for info in infos:
            rel = info.filename.replace("\\", "/")
            dest = (root / rel).resolve()
            if root not in dest.parents and dest != root:
                raise InputError(f"archive entry {info.filename!r} leaves the extraction folder",
                                 file=str(fmu))
            if info.is_dir():
                dest.mkdir(parents=True, exist_ok=True)
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.is_symlink() or dest.exists():
                raise InputError(f"archive entry {info.filename!r} appears twice", file=str(fmu))
            fd = os.open(dest, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
            with zf.open(info) as src, os.fdopen(fd, "wb") as out:
                left = info.file_size
                while True:
                    chunk = src.read(1 << 20)
                    if not chunk:
                        break
                    written += len(chunk)
                    left -= len(chunk)
                    if written > MAX_TOTAL_BYTES or left < 0:
                        raise InputError("archive expands beyond its declared size (zip bomb?)",
                                         file=str(fmu))
                    out.write(chunk)
            os.chmod(dest, 0o700 if rel.startswith("binaries/") else 0o600)


class SharedExtraction:
    """One checked extraction per FMU file for every unit of a run that uses it (``Unit.extract`` and
    ``Unit.release``): an FMU used by several units (two slip rings, a motor per axis) is checked
    and extracted once, and its folder is removed with its last user.  FMI 2.0 and 3.0 let several
    instances share one extracted FMU unless it declares ``canBeInstantiatedOnlyOncePerProcess``.
    """

    def __init__(self, extract=None):
        self._extract = extract if extract is not None else safe_extract
        self._folders: dict[Path, Path] = {}
        self._users: dict[Path, int] = {}

    def extract(self, fmu: Path) -> Path:
        key = Path(fmu).resolve()
        if key not in self._folders:
            self._folders[key] = self._extract(fmu)
            self._users[key] = 0
        self._users[key] += 1
        return self._folders[key]

    def release(self, folder: Path) -> None:
        key = next((k for k, f in self._folders.items() if f == folder), None)
        if key is None:  # not one of ours (a caller set another extraction): remove it as the unit would
            shutil.rmtree(folder, ignore_errors=True)
            return
        self._users[key] -= 1
        if self._users[key] <= 0:
            shutil.rmtree(self._folders.pop(key), ignore_errors=True)
            del self._users[key]
