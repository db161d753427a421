"""Streaming readers of raw IR sequences.

Every reader gives frames in chunks, as float32 in *normalised units*
(``counts / full_scale``), so memory is bounded by the chunk size whatever the
sequence length. ``full_scale`` is ``2**bits - 1`` for integer data (bits from
the dtype unless given); for float data without a given full scale it comes
from the data (``data_full_scale``: a high percentile of |y| over the first
frames), so float frames in counts, kelvin or 0..1 all reach the estimators in
the same normalised range and their step sizes mean the same. It is recorded
in the outputs so that frames are written back in the input's own units.

Formats:

* ``.npy`` of shape (T, H, W), any integer or float dtype (memory-mapped);
* raw binary (``shape=(H, W)``, ``dtype``, ``header_bytes``,
  ``frame_header_bytes``), memory-mapped;
* multi-page TIFF, through OpenImageIO;
* image sequences (EXR, TIFF, PNG, ...) given as a glob (``frames/*.png``), a
  printf pattern (``frames/f%04d.exr``) or a directory, through OpenImageIO,
  with integer counts kept as integers (uint16 read as uint16).

Globs and directories are taken in natural order (``f2`` before ``f10``);
hidden files and nuc-warp outputs other than frames (``parameters.exr``, or an
EXR whose ``nucwarp:`` metadata has no frame index) are left out. A printf
pattern may start at any index; a gap in its indices is an error.

Float input holding NaN or Inf is an error (nothing is masked), and so are
integer counts above the full scale (``--bits`` too small, or the wrong byte
order): ``validate`` scans the sequence chunk by chunk before any output is
written.
"""

from __future__ import annotations

import glob
import os
import re

import numpy as np

from .errors import InputError

IMAGE_EXTENSIONS = (".exr", ".tif", ".tiff", ".png", ".pgm", ".ppm", ".dpx", ".hdr", ".jpg", ".jpeg")
RAW_EXTENSIONS = (".raw", ".bin", ".dat", ".gray")
RAW_DTYPES = ("u1", "u2", "u4", "f4")
_PRINTF = re.compile(r"%(0?\d*)d")
# nuc-warp outputs in a folder that are not frames (never read as input frames)
NON_FRAME_OUTPUTS = ("parameters.exr",)


def display_path(path) -> str:
    """A path as printable text: bytes that are not UTF-8 as \\xNN escapes."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def check_utf8_path(path: str, what: str = "file") -> None:
    """OpenImageIO takes UTF-8 paths only: refuse any other name, naming it."""
    try:
        os.fsencode(path).decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{what} name {display_path(path)} is not valid UTF-8 (OpenImageIO takes UTF-8 "
                         f"paths only): rename it") from None


def natural_key(path: str) -> list:
    """Sort key of natural order: digit runs compare as numbers (f2 < f10)."""
    return [(0, int(t), t) if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", path)]

# Full scale of float data: this percentile of |y| over the first frames (at
# most SCALE_FRAMES frames, SCALE_VALUES values sampled). A percentile rather
# than the maximum, so that a few hot pixels do not shrink the scene's range.
SCALE_PERCENTILE = 99.9
SCALE_FRAMES = 32
SCALE_VALUES = 1 << 20
SCALE_READ_VALUES = 1 << 22  # fewer frames than SCALE_FRAMES when they are large


def default_full_scale(dtype: np.dtype, bits: int | None = None) -> float:
    """Value of 1.0 in normalised units for samples of ``dtype`` (1.0 for
    float samples; readers use ``data_full_scale`` for those instead).

    Args:
        dtype: sample dtype of the source.
        bits: significant bits of integer counts (e.g. 14 for a Lepton stored
            as uint16); default: the dtype's width.
    """
    dtype = np.dtype(dtype)
    if bits is not None:
        if not 1 <= bits <= 32:
            raise InputError(f"bits must be in 1..32, got {bits}")
        return float(2**bits - 1)
    if dtype.kind in "ui":
        return float(np.iinfo(dtype).max)
    if dtype.kind == "f":
        return 1.0
    raise InputError(f"unsupported sample dtype {dtype}: expected integer or float")


def data_full_scale(frames: np.ndarray) -> float:
    """Full scale of float frames from their own range: the SCALE_PERCENTILE
    percentile of |y| over at most SCALE_VALUES evenly sampled finite values
    (1.0 when there are none or all are 0). Normalised frames then lie
    mostly in [-1, 1] whatever the units (counts, kelvin, radiance)."""
    values = np.asarray(frames).reshape(-1)
    values = values[:: max(1, values.size // SCALE_VALUES)]
    values = np.abs(values[np.isfinite(values)], dtype=np.float64)
    scale = float(np.percentile(values, SCALE_PERCENTILE)) if values.size else 0.0
    return scale if scale > 0 and np.isfinite(scale) else 1.0


class FrameReader:
    """A sequence of frames read in chunks.

    Attributes:
        name: a short name of the source (file stem), used to name outputs.
        path: the source path or pattern.
        files: the input files (used to refuse writing over them).
        num_frames, height, width: sequence shape (T, H, W).
        dtype: sample dtype of the source.
        full_scale: counts (input units) per normalised unit.
        full_scale_source: where it came from: ``given``, ``bits``, ``dtype``
            (the integer dtype's maximum) or ``data`` (float input,
            ``data_full_scale`` of the first frames).
    """

    name: str
    path: str
    files: list
    num_frames: int
    height: int
    width: int
    dtype: np.dtype
    full_scale: float
    full_scale_source: str

    @property
    def shape(self) -> tuple:
        return (self.num_frames, self.height, self.width)

    def read_counts(self, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) in the source dtype, shape (n, H, W)."""
        raise NotImplementedError

    def read(self, start: int, stop: int, out: np.ndarray | None = None) -> np.ndarray:
        """Frames [start, stop) as float32 normalised units, shape (n, H, W).

        Raises:
            InputError: a float frame holds NaN or Inf (integer counts above
                the full scale are found by ``validate``, before the run).
        """
        counts = self.read_counts(start, stop)
        if out is None:
            out = np.empty(counts.shape, dtype=np.float32)
        np.multiply(counts, np.float32(1.0 / self.full_scale), out=out, casting="unsafe")
        if self.dtype.kind == "f":
            self._check_finite(out, start)
        return out

    def chunks(self, chunk_frames: int):
        """Yield ``(start, frames)`` with frames float32 (n, H, W), n <= chunk_frames."""
        if chunk_frames < 1:
            raise InputError(f"chunk size must be >= 1 frame, got {chunk_frames}")
        for start in range(0, self.num_frames, chunk_frames):
            yield start, self.read(start, min(start + chunk_frames, self.num_frames))

    def validate(self, chunk_frames: int = 64) -> None:
        """Check the whole sequence before any output is written, chunk by
        chunk: float data for NaN/Inf, integer counts for values above the full
        scale (not scanned when the dtype cannot hold one, e.g. uint16 data
        without --bits). A sequence checked once for its full scale is not
        read again (a Dask task checks its members before their group runs)."""
        if getattr(self, "_validated_for", None) == self.full_scale:
            return
        check_finite, check_range = self.dtype.kind == "f", self._counts_can_exceed()
        if not (check_finite or check_range):
            return
        for start in range(0, self.num_frames, chunk_frames):
            block = self.read_counts(start, min(start + chunk_frames, self.num_frames))
            if check_finite:
                self._check_finite(block, start)
            if check_range:
                self._check_range(block, start)
        self._validated_for = self.full_scale

    def frame_file(self, index: int) -> str:
        """The file that holds frame ``index`` (for error messages)."""
        return self.path

    def _check_finite(self, block: np.ndarray, start: int) -> None:
        finite = np.isfinite(block)
        if not finite.all():
            k, i, j = np.argwhere(~finite)[0]
            raise InputError(
                f"{self.frame_file(start + k)}: frame {start + k} has a non-finite value ({block[k, i, j]}) at "
                f"row {i}, column {j}; NaN/Inf input is not supported (replace bad pixels first)"
            )

    def _counts_can_exceed(self) -> bool:
        return self.dtype.kind in "ui" and np.iinfo(self.dtype).max > self.full_scale

    def _check_range(self, block: np.ndarray, start: int) -> None:
        if block.size and block.max() > self.full_scale:
            k, i, j = np.argwhere(block > self.full_scale)[0]
            source = {"bits": " (from --bits)", "given": " (--full-scale)"}.get(self.full_scale_source, "")
            raise InputError(
                f"{self.frame_file(start + k)}: frame {start + k} has the count {block[k, i, j]} at row {i}, "
                f"column {j}, above the full scale {self.full_scale:g}{source}; {self._range_hint()}"
            )

    def _range_hint(self) -> str:
        return "check --bits or --full-scale"

    def close(self) -> None:
        pass

    def _init_full_scale(self, full_scale: float | None, bits: int | None) -> None:
        """Set ``full_scale`` (after ``_set_shape``: float input reads its
        first frames)."""
        if full_scale:
            self.full_scale, self.full_scale_source = float(full_scale), "given"
        elif bits is not None or self.dtype.kind != "f":
            width = 8 * self.dtype.itemsize
            if bits is not None and self.dtype.kind in "ui" and bits > width:  # 2^bits - 1 cannot be reached
                raise InputError(f"{self.path}: --bits {bits} is more than the {width} bits of its {self.dtype.name} "
                                 f"samples; give the bits the camera delivers (at most {width}) or --full-scale")
            self.full_scale = default_full_scale(self.dtype, bits)
            self.full_scale_source = "dtype" if bits is None else "bits"
        else:
            frames = min(self.num_frames, SCALE_FRAMES, max(1, SCALE_READ_VALUES // (self.height * self.width)))
            self.full_scale, self.full_scale_source = data_full_scale(self.read_counts(0, frames)), "data"

    def _set_shape(self, num_frames: int, height: int, width: int) -> None:
        if num_frames < 1:
            raise InputError(f"{self.path}: empty input (no frames)")
        if height < 1 or width < 1:
            raise InputError(f"{self.path}: bad frame size {height}x{width}")
        self.num_frames, self.height, self.width = int(num_frames), int(height), int(width)


class ArrayReader(FrameReader):
    """Frames from an in-memory or memory-mapped array of shape (T, H, W)."""

    def __init__(self, frames: np.ndarray, name: str = "array", bits: int | None = None,
                 full_scale: float | None = None, path: str | None = None):
        frames = frames if isinstance(frames, np.ndarray) else np.asarray(frames)
        self.path = path or name
        self.name = name
        self.files = [os.path.abspath(path)] if path else []
        if frames.ndim != 3:
            raise InputError(f"{self.path}: expected frames of shape (T, H, W), got shape {frames.shape}")
        self.dtype = frames.dtype
        self._frames = frames
        self._set_shape(*frames.shape)
        self._init_full_scale(full_scale, bits)

    def read_counts(self, start, stop):
        return self._frames[start:stop]


class NpyReader(ArrayReader):
    """A ``.npy`` file of shape (T, H, W), memory-mapped."""

    def __init__(self, path: str, bits: int | None = None, full_scale: float | None = None):
        try:
            with open(path, "rb") as f:
                magic = f.read(6)
            if magic != b"\x93NUMPY":  # np.load would try a pickle and say so: misleading for a broken file
                raise InputError(f"{path}: not a .npy file (it does not start with the NPY header; "
                                 f"{os.path.getsize(path)} bytes)")
            frames = np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: not a readable .npy file ({exc})") from None
        super().__init__(frames, _stem(path), bits, full_scale, path)


class RawReader(FrameReader):
    """Raw binary frames: an optional file header, then frames of H*W samples,
    each optionally preceded by a per-frame record header."""

    def __init__(self, path: str, shape: tuple, dtype: str = "u2", header_bytes: int = 0,
                 frame_header_bytes: int = 0, bits: int | None = None, full_scale: float | None = None):
        self.path, self.name, self.files = path, _stem(path), [os.path.abspath(path)]
        if shape is None or len(shape) != 2:
            raise InputError(f"{path}: raw input needs the frame shape (--shape H W)")
        height, width = (int(v) for v in shape)
        if height < 1 or width < 1:
            raise InputError(f"{path}: frame shape must be at least 1x1 (--shape H W), got {height}x{width}")
        sample = np.dtype(_raw_dtype(dtype))
        if header_bytes < 0 or frame_header_bytes < 0:
            raise InputError("header sizes must be >= 0 bytes")
        frame_bytes = height * width * sample.itemsize
        record_bytes = frame_bytes + frame_header_bytes
        size = os.path.getsize(path)
        payload = size - header_bytes
        if payload < 0 or payload % record_bytes:
            raise InputError(
                f"{path}: {size} bytes is not a {header_bytes}-byte header plus whole frames of "
                f"{record_bytes} bytes ({frame_header_bytes} header + {height}x{width} {sample.str}); "
                f"check --shape, --dtype and the header sizes"
            )
        num_frames = payload // record_bytes
        self.dtype = sample
        self._set_shape(num_frames, height, width)
        record = np.dtype([("header", f"V{frame_header_bytes}"), ("pixels", sample, (height, width))]) \
            if frame_header_bytes else np.dtype([("pixels", sample, (height, width))])
        self._records = np.memmap(path, dtype=record, mode="r", offset=header_bytes, shape=(num_frames,))
        if sample.itemsize > 1 and str(dtype)[:1] not in "<>=" and num_frames:
            self._check_byte_order(path)
        self._init_full_scale(full_scale, bits)

    def _check_byte_order(self, path: str) -> None:
        """Refuse a file whose first frame is noise-like in the byte order read
        (no prefix: little-endian) but smooth in the other: a big-endian file
        read as little-endian, or the reverse. An explicit '<' or '>' skips it."""
        first = np.asarray(self._records["pixels"][0])
        native, swapped = _roughness(first), _roughness(first.byteswap())
        if native > 0.01 and swapped * 8 < native:
            other = ">" + self.dtype.str[1:] if self.dtype.byteorder != ">" else "<" + self.dtype.str[1:]
            raise InputError(
                f"{path}: the samples look byte-swapped: read as '{self.dtype.str}' the first frame is noise "
                f"(neighbour differences {min(native, 9.99):.0%}{'+' if native > 9.99 else ''} of its level), as "
                f"'{other}' smooth ({swapped:.2%}); "
                f"give --dtype '{other}' (or '{self.dtype.str}' to read it as it is)")

    def read_counts(self, start, stop):
        return self._records["pixels"][start:stop]

    def _range_hint(self):
        if self.dtype.itemsize == 1:
            return super()._range_hint()
        other = ("<" if self.dtype.byteorder == ">" else ">") + self.dtype.str[1:]
        return f"check --bits or --full-scale, and the byte order (this file was read as {self.dtype.str}; try --dtype '{other}')"


class TiffReader(FrameReader):
    """A multi-page TIFF (one frame per subimage), through OpenImageIO."""

    def __init__(self, path: str, bits: int | None = None, full_scale: float | None = None):
        import OpenImageIO as oiio

        self.path, self.name, self.files = path, _stem(path), [os.path.abspath(path)]
        check_utf8_path(path)
        self._input = oiio.ImageInput.open(path)
        if self._input is None:
            raise InputError(f"{path}: cannot open ({_oiio_reason(oiio.geterror())})")
        spec = self._input.spec()
        pages = 0
        while self._input.seek_subimage(pages, 0):
            s = self._input.spec()
            if (s.height, s.width) != (spec.height, spec.width):
                raise InputError(f"{path}: page {pages} is {s.height}x{s.width}, page 0 is {spec.height}x{spec.width}")
            pages += 1
        self._input.geterror()  # clear the failed seek past the last page: not an error of a later read
        self.dtype = _spec_dtype(spec)
        self._format = _read_format(spec)
        self._set_shape(pages, spec.height, spec.width)
        self.read_counts(pages - 1, pages)  # a file cut short loses its last page's data: refuse it now
        self._init_full_scale(full_scale, bits)

    def read_counts(self, start, stop):
        out = np.empty((stop - start, self.height, self.width), dtype=self.dtype)
        for k in range(start, stop):
            if not self._input.seek_subimage(k, 0):
                raise InputError(f"{self.path}: cannot read frame {k} (page {k}): "
                                 f"{_oiio_reason(self._input.geterror())}")
            out[k - start] = _first_channel(self._input.read_image(self._format), self._input, self.path, k,
                                            f"page {k}")
        return out

    def close(self):
        self._input.close()


class ImageSequenceReader(FrameReader):
    """One image file per frame, in sorted (or pattern) order."""

    def __init__(self, files: list, path: str, bits: int | None = None, full_scale: float | None = None,
                 skip_outputs: bool = False):
        """``skip_outputs``: leave out EXRs that nuc-warp wrote and that are
        not frames (``nucwarp:`` metadata without ``nucwarp:frame``)."""
        import OpenImageIO as oiio

        self.path = path
        self.name = _sequence_name(path)
        for f in files:
            check_utf8_path(f)
        shapes = {}
        dtypes = set()
        kept = []
        for f in files:
            inp = oiio.ImageInput.open(f)
            if inp is None:
                raise InputError(f"{f}: cannot open ({_oiio_reason(oiio.geterror())})")
            spec = inp.spec()
            inp.close()
            if skip_outputs and _is_nucwarp_non_frame(spec):
                continue
            kept.append(f)
            shapes.setdefault((spec.height, spec.width), f)
            dtypes.add(_spec_dtype(spec))
        if len(shapes) > 1:
            (s0, f0), (s1, f1) = list(shapes.items())[:2]
            raise InputError(
                f"{path}: mismatched frame shapes: {f0} is {s0[0]}x{s0[1]}, {f1} is {s1[0]}x{s1[1]}"
            )
        if len(dtypes) > 1:
            raise InputError(f"{path}: mixed sample types {sorted(str(d) for d in dtypes)}")
        if not kept:
            raise InputError(f"{path}: empty input (no image files match)")
        (height, width), = shapes
        self.files = [os.path.abspath(f) for f in kept]
        self.dtype = dtypes.pop()
        self._set_shape(len(kept), height, width)
        self._files = kept
        self._init_full_scale(full_scale, bits)

    def frame_file(self, index):
        return self._files[index]

    def read_counts(self, start, stop):
        import OpenImageIO as oiio

        out = np.empty((stop - start, self.height, self.width), dtype=self.dtype)
        for k in range(start, stop):
            f = self._files[k]
            inp = oiio.ImageInput.open(f)
            if inp is None:
                raise InputError(f"{f}: cannot read frame {k}: {_oiio_reason(oiio.geterror())}")
            try:
                spec = inp.spec()
                if (spec.height, spec.width) != (self.height, self.width):
                    raise InputError(f"{f}: frame {k} is now {spec.height}x{spec.width}, expected "
                                     f"{self.height}x{self.width} (the file changed during the run)")
                out[k - start] = _first_channel(inp.read_image(_read_format(spec)), inp, f, k)
            finally:
                inp.close()
        return out


def open_sequence(path: str, *, shape: tuple | None = None, dtype: str | None = None,
                  header_bytes: int = 0, frame_header_bytes: int = 0, bits: int | None = None,
                  full_scale: float | None = None) -> FrameReader:
    """Open a sequence, choosing the reader from the path.

    Args:
        path: a ``.npy`` file, a raw file (with ``shape``), a TIFF, an image
            glob/printf pattern, or a directory of images.
        shape: (H, W) of raw frames; giving it selects the raw reader.
        dtype: raw sample type: u1, u2, u4 or f4, little-endian unless
            prefixed with ``>`` (``<`` for little-endian is accepted).
        header_bytes, frame_header_bytes: raw file header and per-frame header.
        bits: significant bits of integer counts (default: the dtype's).
        full_scale: counts per normalised unit, overriding ``bits``.

    Raises:
        InputError: missing file, unknown format, bad raw size, mismatched
            frame shapes, empty input.
    """
    if full_scale is not None and not (np.isfinite(full_scale) and full_scale > 0):
        raise InputError(f"full scale must be a positive number, got {full_scale}")
    kw = dict(bits=bits, full_scale=full_scale)
    if _is_pattern(path):
        return ImageSequenceReader(_expand_pattern(path), path, skip_outputs=True, **kw)
    if os.path.isdir(path):
        files = sorted((os.path.join(path, f) for f in os.listdir(path)
                        if f.lower().endswith(IMAGE_EXTENSIONS) and _may_be_frame(f)), key=natural_key)
        return ImageSequenceReader(files, path, skip_outputs=True, **kw)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    if shape is not None or ext in RAW_EXTENSIONS:
        return RawReader(path, shape, dtype or "u2", header_bytes, frame_header_bytes, **kw)
    if dtype is not None or header_bytes or frame_header_bytes:
        raise InputError(f"{path}: --dtype and header sizes apply to raw input only (give --shape H W)")
    if ext == ".npy":
        return NpyReader(path, **kw)
    if ext in (".tif", ".tiff"):
        return TiffReader(path, **kw)
    if ext in IMAGE_EXTENSIONS:
        return ImageSequenceReader([path], path, **kw)
    raise InputError(
        f"{path}: unknown format '{ext or '(no extension)'}': expected .npy, raw ({', '.join(RAW_EXTENSIONS)} "
        f"or --shape H W), multi-page TIFF, or an image pattern/directory ({', '.join(IMAGE_EXTENSIONS)})"
    )


def _roughness(frame: np.ndarray) -> float:
    """Median |difference| of neighbouring samples over the median |sample|
    of a frame's finite samples (inf where it has too few or a zero level):
    ~1e-3 for an IR image, ~1 for bytes read in the wrong order."""
    with np.errstate(all="ignore"):  # a byte-swapped float frame holds NaN and huge values
        x = frame.astype(np.float64).ravel()
        d = np.abs(np.diff(x))
    d, x = d[np.isfinite(d)], x[np.isfinite(x)]
    level = np.median(np.abs(x)) if x.size >= 16 else 0.0
    return float(np.median(d) / level) if level > 0 and d.size else float("inf")


def _raw_dtype(dtype: str) -> str:
    order = "<"
    code = str(dtype)
    if code[:1] in "<>=|":
        order, code = ("<" if code[0] in "<=|" else ">"), code[1:]
    if code not in RAW_DTYPES:
        raise InputError(f"raw dtype must be one of {', '.join(RAW_DTYPES)} (optionally '>' for big-endian), got '{dtype}'")
    return order + code


def _is_pattern(path: str) -> bool:
    return any(c in path for c in "*?[") or bool(_PRINTF.search(path))


def _expand_pattern(path: str) -> list:
    """The files of a glob (natural order) or of a printf pattern (index order,
    from whatever index comes first; a gap is an error naming the first
    missing index)."""
    if not _PRINTF.search(path):
        return sorted((f for f in glob.glob(path) if _may_be_frame(os.path.basename(f))), key=natural_key)
    folder, name = os.path.split(path)
    if _PRINTF.search(folder):
        raise InputError(f"{path}: a printf pattern (%d) is supported in the file name only")
    parts = _PRINTF.split(name)  # literal, width, literal, width, ... literal
    regex = "".join(re.escape(p) if i % 2 == 0 else r"(\d+)" for i, p in enumerate(parts))
    indices = {}
    try:
        names = os.listdir(folder or ".")
    except (FileNotFoundError, NotADirectoryError):
        names = []
    for f in names:
        m = re.fullmatch(regex, f)
        if m is None:
            continue
        k = int(m.group(1))
        if _PRINTF.sub(lambda g: ("%" + g.group(1) + "d") % k, name) == f:  # exact padding, one index
            indices[k] = os.path.join(folder, f)
    if not indices:
        return []
    found = sorted(indices)
    for expected, k in enumerate(found, start=found[0]):
        if k != expected:
            missing = _PRINTF.sub(lambda g: ("%" + g.group(1) + "d") % expected, name)
            raise InputError(f"{path}: index {expected} is missing ({missing}): the pattern holds indices "
                             f"{found[0]}..{expected - 1} then {k}..{found[-1]} ({len(found)} files); "
                             f"fill the gap or use a glob")
    return [indices[k] for k in found]


def _may_be_frame(name: str) -> bool:
    """Not a hidden file (e.g. a writer's temporary file) nor a nuc-warp
    output that is not a frame."""
    return not name.startswith(".") and name.lower() not in NON_FRAME_OUTPUTS


def _is_nucwarp_non_frame(spec) -> bool:
    names = {a.name for a in spec.extra_attribs}
    return any(n.startswith("nucwarp:") for n in names) and "nucwarp:frame" not in names


def _stem(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]


def _sequence_name(path: str) -> str:
    if os.path.isdir(path):
        return os.path.basename(os.path.normpath(path))
    head = os.path.basename(path)
    stem = re.sub(r"[*?\[\]]|%0?\d*d", "", os.path.splitext(head)[0]).strip("_-. ")
    return stem or os.path.basename(os.path.dirname(os.path.abspath(path))) or "sequence"


def _spec_dtype(spec) -> np.dtype:
    name = str(spec.format)
    table = {"uint8": np.uint8, "uint16": np.uint16, "uint32": np.uint32, "int8": np.int8, "int16": np.int16,
             "int32": np.int32, "half": np.float32, "float": np.float32, "double": np.float64}
    if name not in table:
        raise InputError(f"unsupported pixel format {name}")
    return np.dtype(table[name])


def _read_format(spec) -> str:
    name = str(spec.format)
    return "float" if name == "half" else name


def _oiio_reason(text: str) -> str:
    """OpenImageIO's error text on one line (it may hold several)."""
    lines = [line.strip() for line in (text or "").splitlines() if line.strip()]
    return "; ".join(dict.fromkeys(lines)) or "unknown reason"


def _first_channel(pixels, inp, path: str, frame: int, where: str = "") -> np.ndarray:
    if pixels is None:
        where = f" ({where})" if where else ""
        raise InputError(f"{path}: cannot read frame {frame}{where}: {_oiio_reason(inp.geterror())} "
                         f"(truncated or corrupt file?)")
    return pixels[..., 0] if pixels.ndim == 3 else pixels
