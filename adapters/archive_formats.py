"""One zip or tar archive opened as a checked index of its members, and its members' reads.

Archives are untrusted: opening one checks every member name (no absolute name, no `..`, no link, no device,
no duplicate) and reads nothing else; a member's size comes from the central directory (zip) or its header
(tar) and is checked against the reader's limit before a byte is inflated; a member cut short is an error.
A compressed tar cannot be read at random: it is indexed in one sequential pass with indexed_gzip (seek points
every MiB, kept in memory), after which any member costs at most one MiB of inflating (benchmarks/archives.py
measures the other ways). adapters/archives.py mounts these as folders and keeps each process's open ones.
"""
from __future__ import annotations

import abc
import hashlib
import io
import re
import stat
import struct
import tarfile
import threading
import zipfile
import zlib
from dataclasses import dataclass
from typing import BinaryIO, Callable

from ..core.errors import InputError

MAX_MEMBERS = 5_000_000  # a KITTI drive holds ~10^4 files; refuses a central directory claiming absurd counts
MAX_NESTED_INFLATE = 1 << 30  # a compressed archive inside an archive is inflated into memory, at most this


@dataclass(frozen=True)
class Member:
    name: str
    size: int  # inflated bytes, as the directory says
    handle: object  # ZipInfo or TarInfo


class Archive(abc.ABC):
    """An opened archive: its checked member index, folders and reads. Thread-safe."""

    def __init__(self, where: str, opener: Callable[[], BinaryIO], size: int):
        self.where, self.opener, self.size = where, opener, size
        self.members: dict[str, Member] = {}
        self.folders: dict[str, set[str]] = {"": set()}
        self.lock = threading.Lock()
        self.fingerprint = ""

    def _add(self, name: str, size: int, handle: object, folder: bool = False) -> None:
        clean = _check_name(self.where, name)
        if clean in self.members or (clean in self.folders and not folder):
            raise InputError(f"{self.where}:{clean}", "appears twice in the archive: refused (which one is meant?)")
        if len(self.members) >= MAX_MEMBERS:
            raise InputError(self.where, f"holds more than {MAX_MEMBERS} members")
        parts = clean.split("/")
        for k in range(len(parts)):
            parent, child = "/".join(parts[:k]), parts[k]
            self.folders.setdefault(parent, set()).add(child)
            if "/".join(parts[:k + 1]) in self.members and k + 1 < len(parts):
                raise InputError(f"{self.where}:{clean}", "lies under a member that is a file")
        if folder:
            self.folders.setdefault(clean, set())
        else:
            if clean in self.folders:
                raise InputError(f"{self.where}:{clean}", "is both a file and a folder in the archive")
            self.members[clean] = Member(clean, size, handle)

    def member(self, name: str) -> Member | None:
        return self.members.get(name)

    def read(self, name: str, limit: int) -> bytes:
        member = self.members[name]
        if member.size > limit:  # the directory's size, before anything is inflated
            raise InputError(f"{self.where}:{name}", f"{member.size} bytes is larger than any such file may be ({limit})")
        data = self._read(member, limit)
        if len(data) != member.size:
            raise InputError(f"{self.where}:{name}", f"archive member cut short ({len(data)} of {member.size} bytes)")
        return data

    @abc.abstractmethod
    def _read(self, member: Member, limit: int) -> bytes:
        """The member's bytes (at most its directory size; `read` checks the count)."""

    @abc.abstractmethod
    def nested(self, name: str) -> Archive:
        """The archive that member `name` holds."""


class _Zip(Archive):
    def __init__(self, where: str, opener: Callable[[], BinaryIO], size: int):
        super().__init__(where, opener, size)
        self.file = opener()
        try:
            self.zip = zipfile.ZipFile(self.file)
            infos = self.zip.infolist()
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, struct.error) as exc:
            raise InputError(where, f"not a readable zip archive ({exc})") from None
        for info in infos:
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise InputError(f"{where}:{info.filename}", "is a link: links in archives are refused")
            self._add(info.filename, info.file_size, info, folder=info.is_dir())
        # the central directory holds every member's name, size and CRC-32: a change to any member changes it
        digest = hashlib.sha256(str(size).encode())
        with self.lock:
            self.file.seek(self.zip.start_dir)
            digest.update(self.file.read(min(size - self.zip.start_dir, 1 << 28)))
        self.fingerprint = "zip-cd-sha256:" + digest.hexdigest()

    def _read(self, member: Member, limit: int) -> bytes:
        info = member.handle
        assert isinstance(info, zipfile.ZipInfo)
        try:
            with self.zip.open(info) as f:  # zipfile's own lock keeps threads' seeks apart
                # no more than the directory says: zipfile stops there and checks the CRC-32 (a lying size fails
                # it); asking for `limit` would have zlib size its buffers for that
                return f.read(member.size)
        except (zipfile.BadZipFile, EOFError, zlib.error, OSError, ValueError, NotImplementedError,
                RuntimeError) as exc:  # RuntimeError: an encrypted member
            raise InputError(f"{self.where}:{member.name}", f"cannot read the archive member ({exc})") from None

    def nested(self, name: str) -> Archive:
        member = self.members[name]
        info = member.handle
        assert isinstance(info, zipfile.ZipInfo)
        where = f"{self.where}:{name}"
        if info.compress_type == zipfile.ZIP_STORED and not info.flag_bits & 1:
            start = self._data_offset(info)
            return open_archive(where, lambda: _Window(self.opener(), start, info.file_size), info.file_size)
        data = self.read(name, MAX_NESTED_INFLATE)  # a compressed inner archive: no seeking into it, so memory
        return open_archive(where, lambda: io.BytesIO(data), len(data))

    def _data_offset(self, info: zipfile.ZipInfo) -> int:
        with self.lock, self.opener() as f:
            f.seek(info.header_offset)
            head = f.read(30)
        if len(head) < 30 or head[:4] != b"PK\x03\x04":
            raise InputError(f"{self.where}:{info.filename}", "bad local header in the zip archive")
        name_len, extra_len = struct.unpack("<HH", head[26:30])
        return info.header_offset + 30 + name_len + extra_len


class _Tar(Archive):
    def __init__(self, where: str, opener: Callable[[], BinaryIO], size: int):
        super().__init__(where, opener, size)
        raw = opener()
        compressed = not where.lower().endswith(".tar")
        self.stream: BinaryIO = _indexed_gzip(raw) if compressed else raw
        # members are read from the unbuffered reader under the buffered one: after a seek the buffered one
        # inflates its whole buffer (4 MiB) whatever the read's size, ~4x the bytes of a PNG member
        self.reader: BinaryIO = getattr(self.stream, "raw", self.stream) if compressed else self.stream
        digest = hashlib.sha256(str(size).encode())
        try:
            with tarfile.open(fileobj=self.stream, mode="r:") as tar:
                for info in tar:  # one sequential pass; the gzip index grows as it goes
                    if info.issym() or info.islnk():
                        raise InputError(f"{where}:{info.name}", "is a link: links in archives are refused")
                    if not (info.isfile() or info.isdir()):
                        raise InputError(f"{where}:{info.name}", "is not a file or folder (a device or FIFO): refused")
                    self._add(info.name, info.size, info, folder=info.isdir())
                    digest.update(f"{info.name}\0{info.size}\0{info.mtime}\0{info.chksum}\n".encode())
            end = self.stream.seek(0, io.SEEK_END)  # inflates to the end: a cut gzip stream fails here
        except InputError:
            raise
        except Exception as exc:  # tarfile, gzip and zran each have their own ways of saying "corrupt"
            raise InputError(where, f"not a readable tar archive ({type(exc).__name__}: {exc})") from None
        for member in self.members.values():
            info = member.handle
            assert isinstance(info, tarfile.TarInfo)
            if info.offset_data + info.size > end:
                raise InputError(f"{where}:{member.name}", f"archive member cut short (the archive ends "
                                                           f"{info.offset_data + info.size - end} bytes into it)")
        if compressed:  # the gzip trailer's CRC-32 covers every inflated byte
            with opener() as f:
                f.seek(max(size - 8, 0))
                digest.update(f.read(8))
        self.fingerprint = "tar-index-sha256:" + digest.hexdigest()

    def _read(self, member: Member, limit: int) -> bytes:
        info = member.handle
        assert isinstance(info, tarfile.TarInfo)
        try:
            with self.lock:
                self.reader.seek(info.offset_data)
                return _read_all(self.reader, min(info.size, limit + 1))
        except Exception as exc:
            raise InputError(f"{self.where}:{member.name}", f"cannot read the archive member ({exc})") from None

    def nested(self, name: str) -> Archive:
        data = self.read(name, MAX_NESTED_INFLATE)
        return open_archive(f"{self.where}:{name}", lambda: io.BytesIO(data), len(data))


def _read_all(f: BinaryIO, n: int) -> bytes:
    """n bytes, or fewer at the end: an unbuffered reader may return less than asked."""
    parts = []
    while n > 0:
        part = f.read(n)
        if not part:
            break
        parts.append(part)
        n -= len(part)
    return b"".join(parts)


def _indexed_gzip(raw: BinaryIO) -> BinaryIO:
    try:
        import indexed_gzip
    except ImportError:  # the index is what makes members cheap; without it every backward seek re-inflates
        import gzip
        return gzip.GzipFile(fileobj=raw)
    return indexed_gzip.IndexedGzipFile(fileobj=raw, spacing=1 << 20, auto_build=True)


class _Window(io.RawIOBase):
    """A read-only, seekable view of bytes start .. start + length of a file (a stored zip inside a zip)."""

    def __init__(self, file: BinaryIO, start: int, length: int):
        self.file, self.start, self.length, self.pos = file, start, length, 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self.pos, io.SEEK_END: self.length}[whence]
        self.pos = max(0, base + offset)
        return self.pos

    def tell(self) -> int:
        return self.pos

    def readinto(self, buffer) -> int:
        n = max(0, min(len(buffer), self.length - self.pos))
        if not n:
            return 0
        self.file.seek(self.start + self.pos)
        data = self.file.read(n)
        buffer[:len(data)] = data
        self.pos += len(data)
        return len(data)

    def close(self) -> None:
        self.file.close()
        super().close()


def _check_name(where: str, name: str) -> str:
    """A member name as a relative path inside the archive, or an InputError naming it."""
    clean = name.rstrip("/")
    parts = clean.split("/")
    if (not clean or "\x00" in name or "\\" in name or name.startswith("/") or re.match(r"^[A-Za-z]:", name)
            or any(p in ("..", "") for p in parts)):
        raise InputError(f"{where}:{name}", "member name is absolute or climbs out of the archive: refused")
    return "/".join(p for p in parts if p != ".")


def open_archive(where: str, opener: Callable[[], BinaryIO], size: int) -> Archive:
    """A zip or a tar by its name; the file handles of one refused on opening are closed."""
    handles: list[BinaryIO] = []

    def tracked() -> BinaryIO:
        handles.append(opener())
        return handles[-1]

    kind = _Zip if where.lower().endswith(".zip") else _Tar
    try:
        return kind(where, tracked, size)
    except BaseException:
        for handle in handles:
            handle.close()
        raise
