"""Point-cloud file I/O: one reader for every scan format flockmap accepts, one atomic PLY writer.

``read_points(path)`` returns ``(points, intensity)``: points Nx3 float64 (metres, in the file's
frame), intensity N float32 or None when the format carries none. Every problem with a file is a
:class:`CloudFileError` whose message is one line, ``"PATH: problem"``.

Formats: ``.bin`` (KITTI Velodyne: float32 x, y, z, intensity records of 16 bytes), ``.ply`` and
``.pcd`` (through Open3D; no intensity), ``.xyz`` (text, 3 columns or 4 with intensity; further
columns such as colours are ignored), ``.npy`` (Nx3 or Nx4, the 4th column is intensity).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from flockmap.io.atomic import atomic_path
from flockmap.errors import CloudFileError

CLOUD_EXTENSIONS = (".bin", ".npy", ".pcd", ".ply", ".xyz")
_BIN_RECORD = 16  # 4 x float32


def _fail(path: Path, problem: str) -> CloudFileError:
    return CloudFileError(f"{path}: {problem}")


def check_cloud_file(path: str | Path) -> Path:
    """The checks that need no read: the file exists, its extension is known, a ``.bin`` has a
    plausible size. Cheap enough to run over a whole sequence before the first frame."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in CLOUD_EXTENSIONS:
        raise _fail(path, f"unknown point-cloud extension '{path.suffix}' (expected one of {', '.join(CLOUD_EXTENSIONS)})")
    try:
        st = path.stat()
    except FileNotFoundError:
        raise _fail(path, "no such file") from None
    except OSError as exc:
        raise _fail(path, f"cannot read ({exc.strerror or exc})") from None
    if not path.is_file():
        raise _fail(path, "not a regular file")
    if st.st_size == 0:
        raise _fail(path, "empty file (0 bytes)")
    if ext == ".bin" and st.st_size % _BIN_RECORD:
        raise _fail(
            path,
            f"size {st.st_size} bytes is not a multiple of {_BIN_RECORD} "
            "(a KITTI .bin holds float32 x, y, z, intensity records); the file is truncated or not a KITTI scan",
        )
    return path


def _read_bin(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_HEADER_MAX = 64 * 1024


def _header(path: Path, end: bytes) -> tuple[list[str], int]:
    """The header's lines and the payload's first byte, for formats whose header ends with ``end``."""
    with open(path, "rb") as f:
        head = f.read(_HEADER_MAX)
    at = head.find(end)
    if at < 0:
        raise _fail(path, f"no '{end.decode().strip()}' line in its first {_HEADER_MAX // 1024} KiB: not a valid "
                          f"{path.suffix.lower()} header")
    stop = head.index(b"\n", at) + 1 if b"\n" in head[at:] else len(head)
    return head[:stop].decode("ascii", "replace").splitlines(), stop


def _check_ply_payload(path: Path) -> None:
    """The data must hold what the header promises: RPly reads a short file as uninitialised points."""
    lines, start = _header(path, b"end_header")
    fmt, elements = None, []
    for line in lines:
        words = line.split()
        if not words:
            continue
        if words[0] == "format" and len(words) > 1:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append([words[1], int(words[2]), 0, False])  # name, count, fixed row bytes, has lists
        elif words[0] == "property" and elements:
            if len(words) >= 5 and words[1] == "list":
                elements[-1][2] += _PLY_SIZES.get(words[2], 1)  # the count; a list may be empty
                elements[-1][3] = True
            elif len(words) >= 3:
                elements[-1][2] += _PLY_SIZES.get(words[1], 4)
    vertices = next((e[1] for e in elements if e[0] == "vertex"), None)
    if fmt is None or vertices is None:
        return  # not a layout we can check; Open3D judges it
    payload = path.stat().st_size - start
    if fmt == "ascii":
        with open(path, "rb") as f:
            f.seek(start)
            rows = sum(1 for row in f if row.strip())
        need = sum(e[1] for e in elements)
        if rows < need:
            raise _fail(path, f"truncated: the header promises {need} data lines ({vertices} vertices), "
                              f"the file holds {rows}")
        return
    need = sum(e[1] * e[2] for e in elements)  # at least this many bytes (lists counted empty)
    if payload < need:
        have = payload // max(elements[0][2], 1) if elements[0][0] == "vertex" else None
        more = f" (room for {have} vertices)" if have is not None else ""
        raise _fail(path, f"truncated: the header promises {vertices} vertices, {need} bytes of data at least, "
                          f"the file holds {payload}{more}")


def _check_pcd_payload(path: Path) -> None:
    """The same for PCD: a header Open3D can size its buffers from, and a payload that holds what
    it promises (``DATA ascii``: lines; ``binary``: bytes; compressed data carries its own sizes).
    Open3D allocates ``WIDTH x HEIGHT`` points up front, so an absurd header is refused here."""
    lines, start = _header(path, b"DATA ")
    fields = {w[0].upper(): w[1:] for w in (line.split() for line in lines) if w}
    try:
        points = int(fields["POINTS"][0])
        width, height = int(fields["WIDTH"][0]), int(fields["HEIGHT"][0])
        sizes = [int(x) for x in fields["SIZE"]]
        counts = [int(x) for x in fields.get("COUNT", ["1"] * len(sizes))]
        data = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError):
        raise _fail(path, "not a valid .pcd header (POINTS, WIDTH, HEIGHT, SIZE and DATA must be whole numbers "
                          "and a data kind)") from None
    if points < 0 or width < 0 or height < 0 or width * height != points or len(counts) != len(sizes) \
            or not all(s in (1, 2, 4, 8) for s in sizes) or not all(0 < c < 1024 for c in counts):
        raise _fail(path, f"inconsistent .pcd header (POINTS {points}, WIDTH {width} x HEIGHT {height}, "
                          f"SIZE {sizes}, COUNT {counts})")
    row = sum(s * c for s, c in zip(sizes, counts))
    payload = path.stat().st_size - start
    if data == "ascii":
        if points > payload:  # each point needs a byte at least: refuse before counting lines
            raise _fail(path, f"truncated: the header promises {points} points, the file holds {payload} bytes of data")
        with open(path, "rb") as f:
            f.seek(start)
            rows = sum(1 for line in f if line.strip())
        if rows < points:
            raise _fail(path, f"truncated: the header promises {points} points, the file holds {rows} lines")
    elif data == "binary":
        if payload < points * row:
            raise _fail(path, f"truncated: the header promises {points} points ({points * row} bytes), the file "
                              f"holds {payload} bytes")
    elif data == "binary_compressed":
        if points * row > 64 * max(payload, 1):  # LZF expands a few times at most
            raise _fail(path, f"the header promises {points} points from {payload} compressed bytes")
    else:
        raise _fail(path, f"unknown .pcd DATA kind {data!r} (ascii, binary or binary_compressed)")


def _read_open3d(path: Path) -> np.ndarray:
    import open3d as o3d

    (_check_ply_payload if path.suffix.lower() == ".ply" else _check_pcd_payload)(path)

    # Open3D reports failures by printing a warning and returning an empty cloud: silence the
    # print (our own error says it in one line) and judge the result.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points, dtype=np.float64)
    if pts.size == 0:
        raise _fail(path, f"Open3D read no points (an empty cloud, or not a valid {path.suffix.lower()} file)")
    return pts


def _read_xyz(path: Path) -> np.ndarray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on a file without data; we say so below
            arr = np.loadtxt(path, dtype=np.float64, comments="#", ndmin=2)
    except ValueError as exc:
        raise _fail(path, f"not a numeric .xyz text file ({str(exc).splitlines()[0]})") from None
    except UnicodeDecodeError:
        raise _fail(path, "not a text file (an .xyz file holds 'x y z [intensity]' lines)") from None
    if arr.size == 0:
        return np.zeros((0, 3))
    if arr.shape[1] < 3:
        raise _fail(path, f"wrong shape: {arr.shape[1]} columns per line, need at least 3 (x y z)")
    return arr if arr.shape[1] == 4 else arr[:, :3]


def _read_npy(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise _fail(path, f"not a plain numeric .npy array ({str(exc).splitlines()[0]})") from None
    if not isinstance(arr, np.ndarray):
        raise _fail(path, "not a single .npy array")
    if arr.ndim != 2 or arr.shape[1] not in (3, 4):
        raise _fail(path, f"wrong shape {arr.shape}: need Nx3 (x, y, z) or Nx4 (x, y, z, intensity)")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise _fail(path, f"wrong dtype {arr.dtype}: need a numeric array")
    return arr


def read_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read one scan: ``(points Nx3 float64, intensity N float32 or None)``.

    Raises :class:`CloudFileError` ("PATH: problem") for a missing or unreadable file, an unknown
    extension, a ``.bin`` whose size is not a multiple of 16 bytes, a wrong array shape, an empty
    cloud, or NaN/inf coordinates.
    """
    path = check_cloud_file(path)
    ext = path.suffix.lower()
    try:
        if ext == ".bin":
            arr = _read_bin(path)
        elif ext in (".ply", ".pcd"):
            arr = _read_open3d(path)
        elif ext == ".xyz":
            arr = _read_xyz(path)
        else:
            arr = _read_npy(path)
    except OSError as exc:
        raise _fail(path, f"cannot read ({exc.strerror or exc})") from None

    if arr.shape[0] == 0:
        raise _fail(path, "empty point cloud (0 points)")
    with np.errstate(invalid="ignore", over="ignore"):  # junk values are judged just below
        points = np.ascontiguousarray(arr[:, :3], dtype=np.float64)
    intensity = np.ascontiguousarray(arr[:, 3], dtype=np.float32) if arr.shape[1] == 4 else None

    bad = ~np.isfinite(points).all(axis=1)
    n_bad = int(bad.sum())
    if n_bad:
        raise _fail(path, f"{n_bad} of {len(points)} points have NaN or inf coordinates")
    if intensity is not None:
        n_bad = int((~np.isfinite(intensity)).sum())
        if n_bad:
            raise _fail(path, f"{n_bad} of {len(points)} intensity values are NaN or inf")
    return points, intensity


def write_points_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write a binary PLY atomically (temp file beside the target, then rename).

    ``colors`` is Nx3, floats in [0, 1] or uint8. The target is untouched if writing fails.
    """
    import open3d as o3d

    path = Path(path)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise _fail(path, f"cannot write points of shape {pts.shape}: need Nx3")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if colors is not None:
        col = np.asarray(colors)
        if col.shape != pts.shape:
            raise _fail(path, f"colors of shape {col.shape} do not match points of shape {pts.shape}")
        col = col.astype(np.float64) / 255.0 if np.issubdtype(col.dtype, np.integer) else col.astype(np.float64)
        pcd.colors = o3d.utility.Vector3dVector(np.clip(col, 0.0, 1.0))
    with atomic_path(path, suffix=".ply") as tmp:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            ok = o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False)
        if not ok:
            raise _fail(path, "Open3D failed to write the PLY file")
    return path
