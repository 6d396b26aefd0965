"""Content-addressed blob files: ``ROOT/ab/abcdef...`` named by their sha256.

Images are stored as PNG bytes (lossless, via ``cv2.imencode``), arrays as
``.npy`` bytes (``np.save``, no pickles). A blob is written to a temporary file
in its final directory, fsynced, renamed into place and the directory fsynced,
so once ``put_bytes`` returns the bytes survive a crash. A blob whose record
never committed is an orphan: harmless, and reused if the same bytes come back.
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import secrets
from pathlib import Path
from typing import Any

import numpy as np

from knowbody_jax.store.atomic import fsync_dir
from knowbody_jax.store.canonical import sha256_hex

__all__ = [
    "BlobRef",
    "BlobStore",
    "BlobError",
    "BlobMissing",
    "BlobCorrupt",
    "MEDIA_PNG",
    "MEDIA_NPY",
]

MEDIA_PNG = "image/png"
MEDIA_NPY = "application/x-npy"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_COLORS = ("rgb", "bgr", "rgba", "bgra", "gray")


class BlobError(Exception):
    pass


class BlobMissing(BlobError, FileNotFoundError):
    pass


class BlobCorrupt(BlobError):
    pass


@dataclasses.dataclass(frozen=True)
class BlobRef:
    """Reference to one blob: its hash, media type, byte size, array layout.

    ``color`` is the channel order of an image as given by the caller (PNG files
    hold BGR(A) as OpenCV writes them, so they view correctly elsewhere).
    """

    sha256: str
    media_type: str
    size: int
    shape: tuple[int, ...]
    dtype: str
    color: str | None = None

    def to_json(self) -> dict:
        d = {
            "sha256": self.sha256,
            "media_type": self.media_type,
            "size": int(self.size),
            "shape": [int(s) for s in self.shape],
            "dtype": self.dtype,
        }
        if self.color is not None:
            d["color"] = self.color
        return d

    @classmethod
    def from_json(cls, d: dict) -> BlobRef:
        return cls(
            sha256=str(d["sha256"]),
            media_type=str(d["media_type"]),
            size=int(d["size"]),
            shape=tuple(int(s) for s in d["shape"]),
            dtype=str(d["dtype"]),
            color=d.get("color"),
        )


class BlobStore:
    """Blob files under ``root`` (created on first write)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def path(self, sha256: str) -> Path:
        if not _HEX64.match(sha256):
            raise ValueError(f"not a sha256 hex digest: {sha256!r}")
        return self.root / sha256[:2] / sha256

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).is_file()

    # -- writing ---------------------------------------------------------
    def put_bytes(self, data: bytes) -> str:
        """Write ``data`` durably; returns its sha256 (idempotent)."""
        digest = sha256_hex(data)
        final = self.path(digest)
        if final.is_file():
            try:
                if sha256_hex(final.read_bytes()) == digest:
                    return digest
            except OSError:
                pass
        self._write_blob_file(final, data)
        return digest

    def _write_blob_file(self, final: Path, data: bytes) -> None:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / f".tmp-{final.name[:16]}-{os.getpid()}-{secrets.token_hex(4)}"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
        fsync_dir(final.parent)

    def put_image(self, image: Any, color: str = "rgb") -> BlobRef:
        """PNG-encode a uint8/uint16 image (H, W) or (H, W, 1|3|4); lossless."""
        import cv2

        img = np.asarray(image)
        if img.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"image dtype must be uint8 or uint16, got {img.dtype}; store floats with put_array")
        if color not in _COLORS:
            raise ValueError(f"color must be one of {_COLORS}, got {color!r}")
        channels = 1 if img.ndim == 2 else (img.shape[2] if img.ndim == 3 and img.shape[2] > 1 else -1)
        expected = {"gray": 1, "rgb": 3, "bgr": 3, "rgba": 4, "bgra": 4}[color]
        if img.ndim not in (2, 3) or channels != expected or img.shape[0] == 0 or img.shape[1] == 0:
            raise ValueError(f"image of shape {img.shape} does not match color {color!r} "
                             f"(expected (H, W) for gray, (H, W, {expected}) otherwise)")
        enc = img
        if color == "rgb":
            enc = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        elif color == "rgba":
            enc = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(enc), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:  # pragma: no cover
            raise BlobError(f"cv2.imencode failed for image of shape {img.shape}")
        data = buf.tobytes()
        digest = self.put_bytes(data)
        return BlobRef(digest, MEDIA_PNG, len(data), tuple(img.shape), img.dtype.name, color)

    def put_array(self, array: Any) -> BlobRef:
        """``.npy``-encode an array (no object dtypes)."""
        arr = np.asarray(array)
        if arr.dtype.hasobject:
            raise ValueError("object arrays cannot be stored (no pickles)")
        bio = io.BytesIO()
        np.save(bio, arr, allow_pickle=False)
        data = bio.getvalue()
        digest = self.put_bytes(data)
        return BlobRef(digest, MEDIA_NPY, len(data), tuple(arr.shape), arr.dtype.str if arr.dtype.names else arr.dtype.name)

    # -- reading ---------------------------------------------------------
    def get_bytes(self, sha256: str, verify: bool = True) -> bytes:
        p = self.path(sha256)
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise BlobMissing(f"blob {sha256} is missing ({p})") from None
        if verify and sha256_hex(data) != sha256:
            raise BlobCorrupt(f"blob {sha256} does not match its hash ({p})")
        return data

    def check(self, sha256: str, size: int | None = None, full: bool = True) -> str | None:
        """``None`` when the blob is intact, else a short description."""
        p = self.path(sha256)
        if not p.is_file():
            return f"blob {sha256[:16]}... is missing"
        if size is not None and p.stat().st_size != size:
            return f"blob {sha256[:16]}... has {p.stat().st_size} bytes, expected {size}"
        if full and sha256_hex(p.read_bytes()) != sha256:
            return f"blob {sha256[:16]}... content does not match its sha256"
        return None

    def load(self, ref: BlobRef) -> np.ndarray:
        """Decode a blob back to the array it was made from."""
        data = self.get_bytes(ref.sha256)
        if ref.media_type == MEDIA_NPY:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        elif ref.media_type == MEDIA_PNG:
            import cv2

            arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if arr is None:
                raise BlobCorrupt(f"blob {ref.sha256} is not a decodable PNG")
            if ref.color == "rgb":
                arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
            elif ref.color == "rgba":
                arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2RGBA)
        else:
            raise BlobError(f"unknown media type {ref.media_type!r}")
        if tuple(arr.shape) != tuple(ref.shape):
            raise BlobCorrupt(f"blob {ref.sha256} decodes to shape {arr.shape}, recorded {ref.shape}")
        return arr
