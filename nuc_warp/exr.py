"""EXR output through OpenImageIO: corrected frames and parameter maps.

Every file is written under a temporary name in the target folder and renamed
into place, so an interrupted run never leaves a half-written frame (the
next run removes a killed run's temporary files:
``manifest.remove_stale_temporaries``).
OpenImageIO writes wrong pixels from a 2D array, so images go out as
(H, W, C).
"""

from __future__ import annotations

import errno
import json
import os
import threading

import numpy as np

from .errors import InputError

LOSSLESS_COMPRESSIONS = ("zip", "zips", "piz", "rle", "none")
LOSSY_COMPRESSIONS = ("dwaa", "dwab", "pxr24", "b44", "b44a")
PIXEL_TYPES = ("half", "float")
# below this many free bytes, a failed write is reported as a full disk
_DISK_FULL_BYTES = 1 << 20
# below this many (or 64 files' worth), a written file is read back before it is renamed into place
_NEARLY_FULL_BYTES = 64 << 20

HALF_MAX = 65504.0  # the largest finite half float


def frame_name(index: int, digits: int = 6) -> str:
    """File name of corrected frame ``index``: ``frame_000042.exr``."""
    return f"frame_{index:0{digits}d}.exr"


def check_compression(compression: str, allow_lossy: bool = False) -> str:
    """Validate an EXR compression name; lossy ones only when asked for."""
    name = compression.lower()
    if name in LOSSY_COMPRESSIONS and not allow_lossy:
        raise InputError(f"compression '{compression}' is lossy: pass --allow-lossy to use it")
    if name not in LOSSLESS_COMPRESSIONS + LOSSY_COMPRESSIONS:
        raise InputError(
            f"unknown EXR compression '{compression}': expected one of {', '.join(LOSSLESS_COMPRESSIONS + LOSSY_COMPRESSIONS)}"
        )
    return name


def _attribute_value(value):
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):  # a path with non-UTF-8 bytes (surrogate escapes) is stored with \\xNN escapes
        return os.fsencode(value).decode("utf-8", "backslashreplace") if _has_surrogates(value) else value
    return json.dumps(value)


def _has_surrogates(text: str) -> bool:
    try:
        text.encode("utf-8")
        return False
    except UnicodeEncodeError:
        return True


def write_exr(path: str, image: np.ndarray, *, pixel_type: str = "half", compression: str = "zip",
              channels: tuple | None = None, attributes: dict | None = None) -> None:
    """Write one EXR atomically (temporary name, then rename).

    Args:
        path: destination ``.exr`` path.
        image: float array (H, W) or (H, W, C).
        pixel_type: ``half`` or ``float``.
        compression: an OpenEXR compression name.
        channels: channel names (default Y for one channel).
        attributes: metadata; strings, ints and floats stored as is, other
            values as JSON strings.

    Raises:
        OSError: OpenImageIO could not write the file (nothing is left behind).
    """
    import OpenImageIO as oiio

    if pixel_type not in PIXEL_TYPES:
        raise InputError(f"pixel type must be one of {PIXEL_TYPES}, got '{pixel_type}'")
    image = np.ascontiguousarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = image[:, :, None]
    height, width, nchannels = image.shape
    spec = oiio.ImageSpec(width, height, nchannels, oiio.HALF if pixel_type == "half" else oiio.FLOAT)
    spec.channelnames = tuple(channels) if channels else (("Y",) if nchannels == 1 else spec.channelnames)
    spec.attribute("compression", compression)
    for key, value in (attributes or {}).items():
        spec.attribute(key, _attribute_value(value))  # idempotent on converted values

    folder, name = os.path.split(path)
    tmp = os.path.join(folder, f".{name}.{os.getpid()}.partial.exr")
    try:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise OSError(errno.EIO, f"cannot create EXR writer ({oiio.geterror()})", path)
        if not out.open(tmp, spec):
            raise _write_error(path, folder, out.geterror())
        ok = out.write_image(image)
        err = out.geterror() if not ok else ""
        if not out.close() and ok:
            ok, err = False, out.geterror()
        if not ok:
            raise _write_error(path, folder, err)
        if _nearly_full(folder, os.path.getsize(tmp)) and not _readable(tmp):
            # OpenImageIO may report success for a file cut short by a full disk
            raise _write_error(path, folder, "the file came out truncated", disk_full=True)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _free_bytes(folder: str) -> int | None:
    try:
        st = os.statvfs(folder or ".")
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def _nearly_full(folder: str, file_bytes: int) -> bool:
    """Free space so low that concurrent writes may have hit a full disk (each
    writer thread's temporary file is freed again when its write fails)."""
    free = _free_bytes(folder)
    return free is not None and free < max(_NEARLY_FULL_BYTES, 64 * file_bytes)


def _readable(path: str) -> bool:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(path)
    if inp is None:
        oiio.geterror()
        return False
    try:
        return inp.read_image("float") is not None
    finally:
        inp.geterror()
        inp.close()


def _write_error(path: str, folder: str, reason: str, disk_full: bool = False) -> OSError:
    """OpenImageIO reports no errno: a nearly full file system is named as the
    cause, since a full disk is by far the likeliest one."""
    reason = "; ".join(line.strip() for line in (reason or "unknown reason").splitlines() if line.strip())
    free = _free_bytes(folder)
    if disk_full or (free is not None and free < _DISK_FULL_BYTES):
        return OSError(errno.ENOSPC, f"no space left on device ({free} bytes free; {reason})"
                       if disk_full else f"no space left on device ({free} bytes free)", path)
    return OSError(errno.EIO, f"write failed ({reason})", path)


def read_exr(path: str) -> tuple:
    """Read an EXR: returns (pixels float32 (H, W, C), attributes dict)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise InputError(f"{path}: cannot open ({oiio.geterror()})")
    try:
        spec = inp.spec()
        pixels = inp.read_image("float")
        attributes = {a.name: a.value for a in spec.extra_attribs}
        attributes["channelnames"] = tuple(spec.channelnames)
    finally:
        inp.close()
    return np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels), attributes


def check_targets(targets: list, protected: list) -> None:
    """Raise InputError when writing any of ``targets`` would replace one of
    the ``protected`` (input) files: same real path (through symlinked folders
    or files), or the same file under another name (a hard link)."""
    real = {os.path.realpath(p): p for p in protected}
    inodes = {}
    for p in protected:
        try:
            st = os.stat(p)
            inodes[(st.st_dev, st.st_ino)] = p
        except OSError:
            pass
    folders = {}  # real path of each target folder, resolved once
    for target in targets:
        folder, name = os.path.split(target)
        if folder not in folders:
            folders[folder] = os.path.realpath(folder or ".")
        hit = real.get(os.path.join(folders[folder], name))
        if hit is None and os.path.lexists(target):  # an existing target may be a link itself
            hit = real.get(os.path.realpath(target))
            try:
                st = os.stat(target)
                hit = hit or inodes.get((st.st_dev, st.st_ino))
            except OSError:
                pass
        if hit is not None:
            raise InputError(f"output {target} would overwrite input file {hit}: choose another output folder")


class FrameWriter:
    """Writes the corrected frames of one sequence into a folder.

    Args:
        folder: output folder (created if missing).
        num_frames: frames that will be written (for the zero padding and the
            overwrite check).
        pixel_type, compression: as in ``write_exr``.
        attributes: metadata written on every frame (the frame index is added).
        overwrite: replace existing outputs; otherwise they are an error,
            raised by ``check`` before anything is written.

    Attributes:
        written: frames written so far.
        clamped: half output: pixels clamped to +-HALF_MAX so far (they would
            be +-Inf in half).
    """

    def __init__(self, folder: str, num_frames: int, *, pixel_type: str = "half", compression: str = "zip",
                 attributes: dict | None = None, overwrite: bool = False):
        self.folder = folder
        self.num_frames = num_frames
        self.digits = max(6, len(str(num_frames - 1)))
        self.pixel_type = pixel_type
        self.compression = compression
        # converted once: every frame carries them
        self.attributes = {k: _attribute_value(v) for k, v in (attributes or {}).items()}
        self.overwrite = overwrite
        self.written = 0
        self.clamped = 0
        self._lock = threading.Lock()

    def path(self, index: int) -> str:
        return os.path.join(self.folder, frame_name(index, self.digits))

    def targets(self) -> list:
        return [self.path(k) for k in range(self.num_frames)]

    def check(self, protected: list = ()) -> None:
        """Refuse before writing: a target that is an input file (compared by
        real path, and by inode for hard links), or that exists without
        ``overwrite``."""
        check_targets(self.targets(), protected)
        existing = []
        for target in self.targets():
            if not self.overwrite and os.path.exists(target):
                existing.append(target)
        if existing:
            raise InputError(
                f"{len(existing)} output file(s) exist already, e.g. {existing[0]}: pass --overwrite to replace them"
            )

    def write(self, index: int, frame: np.ndarray) -> str:
        os.makedirs(self.folder, exist_ok=True)
        path = self.path(index)
        clamped = 0
        # two reductions (cheap beside the encoding): no NaN/Inf is written (the
        # pipeline stops a run on non-finite normalised values; this catches
        # finite ones that overflow when scaled to counts), and half clamps
        high, low = frame.max(), frame.min()
        if not (np.isfinite(high) and np.isfinite(low)):
            raise InputError(f"{path}: frame {index} holds NaN/Inf in output units (the correction diverged); "
                             f"not written")
        if self.pixel_type == "half" and (high > HALF_MAX or low < -HALF_MAX):
            clamped = int(np.count_nonzero(np.abs(frame) > HALF_MAX))
            frame = np.clip(frame, -HALF_MAX, HALF_MAX)
        try:
            write_exr(path, frame, pixel_type=self.pixel_type, compression=self.compression,
                      attributes={**self.attributes, "nucwarp:frame": int(index)})
        except OSError as exc:  # name the frame: the one-line error of the CLI shows it
            raise OSError(exc.errno, f"cannot write frame {index}: {exc.strerror or exc}", path) from exc
        with self._lock:  # writes come from a thread pool
            self.written += 1
            self.clamped += clamped
        return path
