"""Atomic file output: a reader never sees a half-written file, a failed write leaves the old one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file ordinary permissions
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


class _ViewFile:
    """A read-only file over a memoryview, for zipfile to read a directory from without copying."""

    def __init__(self, view: memoryview) -> None:
        self.view, self.pos = view, 0

    def seek(self, offset: int, whence: int = 0) -> int:
        self.pos = offset if whence == 0 else self.pos + offset if whence == 1 else len(self.view) + offset
        return self.pos

    def tell(self) -> int:
        return self.pos

    def read(self, n: int = -1) -> bytes:
        end = len(self.view) if n is None or n < 0 else min(self.pos + n, len(self.view))
        out = bytes(self.view[self.pos:end])
        self.pos = end
        return out

    def seekable(self) -> bool:
        return True


def stored_members(data: bytes | memoryview) -> dict[str, memoryview]:
    """The members of a zip archive held in memory (``data``), each a view into it: no copy and no
    CRC check (the caller checks a digest of the whole, or trusts where it came from). Every member
    must be stored uncompressed, as ``np.savez`` and ronaf's plan payloads store them. ValueError
    where ``data`` is not such an archive or a member runs past its end."""
    import struct
    import zipfile

    view = memoryview(data).cast("B")
    try:
        with zipfile.ZipFile(_ViewFile(view)) as z:  # the central directory only
            infos = z.infolist()
    except zipfile.BadZipFile as e:
        raise ValueError(f"not a zip archive ({e})") from None
    out = {}
    for info in infos:
        if info.compress_type != zipfile.ZIP_STORED:
            raise ValueError(f"{info.filename} is compressed")
        h = info.header_offset
        if bytes(view[h:h + 4]) != b"PK\x03\x04":
            raise ValueError(f"{info.filename}: no local header where the directory puts it")
        name_len, extra_len = struct.unpack_from("<HH", view, h + 26)
        start = h + 30 + name_len + extra_len
        if start + info.file_size > len(view):
            raise ValueError(f"{info.filename} runs past the end of the archive (truncated?)")
        out[info.filename] = view[start:start + info.file_size]
    return out


def npz_arrays(data: bytes | memoryview) -> dict:
    """The arrays of an uncompressed .npz (``np.savez``) held in memory, by name, as read-only views
    into ``data`` (``stored_members``: no copy and no CRC check). Object arrays are refused (they
    would need unpickling). ValueError naming what is wrong."""
    import io

    import numpy as np
    from numpy.lib import format as npy

    out = {}
    for name, m in stored_members(data).items():
        head = io.BytesIO(bytes(m[:min(len(m), 65536 + 16)]))  # a .npy header is at most 64 KiB
        try:
            version = npy.read_magic(head)
            read_header = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
            shape, fortran, dtype = read_header(head)
        except ValueError as e:
            raise ValueError(f"{name}: not a .npy member ({e})") from None
        if dtype.hasobject:
            raise ValueError(f"{name}: an object array")
        count = int(np.prod(shape, dtype=np.int64))
        if head.tell() + count * dtype.itemsize > len(m):
            raise ValueError(f"{name}: shorter than its header says (truncated?)")
        arr = np.frombuffer(m, dtype=dtype, count=count, offset=head.tell())
        out[name[:-4] if name.endswith(".npy") else name] = arr.reshape(shape, order="F" if fortran else "C")
    return out
