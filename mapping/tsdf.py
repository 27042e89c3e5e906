"""The dense RGB-D map: a small facade over Open3D's TSDF integration, with keyframe re-integration.

Back end, chosen by measurement (640x480 frames of ICL-NUIM living room 1, every 5th frame = 43
frames, 1 cm voxels, 4 cm truncation, 4 m depth limit, the 2-core development machine; medians):

* ``o3d.t.geometry.VoxelBlockGrid`` (tensor API, CPU): 17.5-19.5 ms a frame with 8^3-voxel blocks
  and both cores free, 32-34 ms on one core (``taskset -c 0``, or another process busy); Open3D's
  default 16^3 blocks take 24-25 ms (their frustum blocks hold more empty space). Mesh extraction
  0.16 s (279,873 triangles). 2 cm voxels integrate in 7 ms (11-12 ms on one core). This is the
  back end.
* ``o3d.pipelines.integration.ScalableTSDFVolume`` (legacy): unusable in Open3D 0.20: every volume
  stays empty (0 triangles, 3 ms a frame of doing nothing). In 0.20 ``create_from_depth_image``
  divides a float depth image by ``depth_scale`` too, and the volume's block allocation
  back-projects the already metric depth with a scale of 1000, so it allocates blocks only within
  millimetres of the camera. ``UniformTSDFVolume`` works but is dense: 180-530 ms a frame for a
  5.12 m cube at 1 cm.

Conventions: poses are ``T_world_camera`` (camera to world, OpenCV camera frame); Open3D wants
the extrinsic ``T_camera_world = inv(T_world_camera)``, which this module computes. Depth images
are HxW float metres with 0 (or NaN/inf, or <= 0) meaning "no measurement"; colour is HxWx3
uint8 RGB.

Depth is quantised to uint16 millimetres before integration (at most 0.5 mm of rounding, far below
a 1 cm voxel); Open3D integrates exactly that image, and it is what a keyframe stores, so
:meth:`TsdfMap.reintegrate` at the same poses reproduces the same volume bit for bit.

Keyframe memory (640x480): ``keyframe_codec="raw"`` keeps the uint16 depth and the uint8 colour
as arrays, 5 bytes a pixel = 1,536,000 bytes, at no CPU cost; ``"compressed"`` (the default)
keeps the depth as a lossless PNG and the colour as a JPEG (quality 95): on ICL-NUIM 149,520
bytes a keyframe on average (depth 69 KB, colour 80 KB; 10x smaller than raw) for 7-11 ms of
encoding per keyframe on the development machine. Reintegration from compressed keyframes
reproduces the geometry exactly and the colours within the JPEG error (0.6 grey levels).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Hashable, Mapping

import numpy as np

from flockmap.geometry import se3
from flockmap.io.atomic import atomic_path
from flockmap.geometry.camera import CameraIntrinsics
from flockmap.errors import FlockmapError
from flockmap.ranges import Count, Percent, Positive

log = logging.getLogger(__name__)

#: Largest deviation of a pose's rotation block from SO(3) that is accepted (``R^T R`` vs I).
POSE_ROTATION_TOL = 1e-4
#: uint16 millimetres hold depths up to this (metres).
_MAX_DEPTH_MM = 65535
CODECS = ("compressed", "raw")


class TsdfError(FlockmapError):
    """A TSDF input was unusable (bad pose, image size or type, unknown keyframe) or there is
    nothing to extract (an empty volume)."""


@dataclass(frozen=True)
class TsdfParams:
    """TSDF settings. Lengths in metres."""

    voxel_length: Positive = 0.01
    sdf_trunc: Positive = 0.04
    depth_max: Positive = 4.0
    #: Voxels per block edge. 8 measured faster than Open3D's default 16 (fewer empty voxels in the
    #: frustum's blocks).
    block_resolution: Count = 8
    #: Blocks allocated up front (20 bytes a voxel: 8,192 blocks of 8^3 are 84 MB). The hash map
    #: doubles when full, and that rehash stalls one integration (0.3-0.9 s at 12k blocks), so
    #: size it for the scene: the ICL-NUIM living-room sequence fills 4,244 blocks at 1 cm.
    initial_blocks: Count = 8192
    #: A voxel is part of the extracted surface when at least this many frames observed it.
    min_observations: Count = 1
    keyframe_codec: str = "compressed"
    jpeg_quality: Percent = 95

    def __post_init__(self) -> None:
        finite = all(np.isfinite(v) for v in (self.voxel_length, self.sdf_trunc, self.depth_max))
        if not finite or self.voxel_length <= 0 or self.depth_max <= 0:
            raise TsdfError(f"TSDF voxel_length and depth_max must be finite and > 0, got {self}")
        if not self.voxel_length <= self.sdf_trunc:
            raise TsdfError(f"TSDF sdf_trunc ({self.sdf_trunc}) must be at least one voxel ({self.voxel_length})")
        if self.depth_max * 1000.0 >= _MAX_DEPTH_MM:
            raise TsdfError(f"TSDF depth_max must be below {_MAX_DEPTH_MM / 1000} m, got {self.depth_max}")
        if self.block_resolution < 2 or self.initial_blocks < 1 or self.min_observations < 1:
            raise TsdfError(f"TSDF block_resolution >= 2, initial_blocks >= 1 and min_observations >= 1, got {self}")
        if self.keyframe_codec not in CODECS:
            raise TsdfError(f"unknown keyframe_codec {self.keyframe_codec!r}: choose {' or '.join(CODECS)}")
        if not 1 <= self.jpeg_quality <= 100:
            raise TsdfError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")


@dataclass
class _Keyframe:
    T_world_camera: np.ndarray
    depth: np.ndarray | bytes  # uint16 mm (raw) or PNG bytes
    rgb: np.ndarray | bytes  # uint8 RGB (raw) or JPEG bytes

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes if isinstance(x, np.ndarray) else len(x) for x in (self.depth, self.rgb))


@dataclass(frozen=True)
class TsdfExport:
    """What :meth:`TsdfMap.export` wrote: ``paths`` maps ``mesh.ply``, ``mesh.obj`` and ``map.ply``
    to their files; the counts are those of the written mesh and point cloud."""

    paths: dict[str, Path]
    triangles: int
    vertices: int
    points: int


@dataclass
class TsdfStats:
    frames_integrated: int = 0
    frames_without_depth: int = 0
    #: Seconds per call of ``integrate``: input checks, depth quantisation and Open3D's integration.
    integrate_s: list[float] = field(default_factory=list)
    #: Seconds per stored keyframe spent encoding it (the ``keyframe_codec``).
    encode_s: list[float] = field(default_factory=list)


class TsdfMap:
    """A coloured TSDF volume (Open3D ``VoxelBlockGrid`` on the CPU) with stored keyframes.

    ``integrate`` fuses one RGB-D frame; with a ``keyframe_id`` it also keeps the frame (compactly,
    see the module notes) so that ``reintegrate`` can rebuild the volume at new poses after a loop
    closure. Frames integrated without an id are not kept and do not survive a reintegration.
    """

    def __init__(self, params: TsdfParams, intrinsics: CameraIntrinsics):
        import open3d as o3d

        self._o3d = o3d
        self.params = params
        self.intrinsics = intrinsics
        self._K = o3d.core.Tensor(intrinsics.K, o3d.core.float64)
        self._trunc_multiplier = float(params.sdf_trunc / params.voxel_length)
        self._keyframes: dict[Hashable, _Keyframe] = {}
        self.stats = TsdfStats()
        self._grid = self._new_grid()

    # ------------------------------------------------------------------------------------------
    # integration

    def integrate(self, rgb: np.ndarray | None, depth_m: np.ndarray, T_world_camera: np.ndarray,
                  keyframe_id: Hashable | None = None) -> None:
        """Fuse one frame. ``rgb`` may be None (depth only; the surface is then grey).

        With ``keyframe_id`` the frame is stored for :meth:`reintegrate`; an id already stored is
        an error. A frame with no valid depth within ``depth_max`` changes nothing in the volume
        (it is still stored as a keyframe).
        """
        t0 = time.perf_counter()
        T = self._check_pose(T_world_camera, f"keyframe {keyframe_id!r}" if keyframe_id is not None else "frame")
        depth_mm = self._quantise_depth(depth_m)
        rgb8 = self._check_rgb(rgb)
        if keyframe_id is not None and keyframe_id in self._keyframes:
            raise TsdfError(f"keyframe {keyframe_id!r} is already stored; reintegrate() moves keyframes")
        self._integrate_mm(self._grid, depth_mm, rgb8, T)
        t1 = time.perf_counter()
        self.stats.integrate_s.append(t1 - t0)
        if keyframe_id is not None:
            self._keyframes[keyframe_id] = self._encode(T, depth_mm, rgb8)
            self.stats.encode_s.append(time.perf_counter() - t1)

    def reintegrate(self, poses: Mapping[Hashable, np.ndarray]) -> int:
        """Reset the volume and integrate every stored keyframe again; return how many.

        ``poses`` maps keyframe ids to their new ``T_world_camera`` (an optimised trajectory);
        keyframes it does not name keep their stored pose. Every pose is checked before anything is
        reset, so a bad input leaves the map as it was. Keyframes are integrated in the order they
        were first stored, so unchanged poses reproduce the same volume exactly. Cost: decoding
        plus integration per keyframe (43 compressed ICL-NUIM keyframes: about 1 s).
        """
        unknown = [k for k in poses if k not in self._keyframes]
        if unknown:
            raise TsdfError(f"reintegrate: {len(unknown)} unknown keyframe id(s), e.g. {unknown[0]!r}")
        checked = {k: self._check_pose(T, f"keyframe {k!r}") for k, T in poses.items()}
        dropped = self.stats.frames_integrated - len(self._keyframes)
        if dropped > 0:
            log.info("reintegrate: %d frame(s) integrated without a keyframe id are not kept", dropped)
        for k, T in checked.items():
            self._keyframes[k].T_world_camera = T
        self._grid = self._new_grid()
        self.stats = TsdfStats()
        for kf in self._keyframes.values():
            depth_mm, rgb8 = self._decode(kf)
            self._integrate_mm(self._grid, depth_mm, rgb8, kf.T_world_camera)
        return len(self._keyframes)

    # ------------------------------------------------------------------------------------------
    # extraction and export

    def extract_mesh(self):
        """The zero level set as a coloured, normal-carrying legacy ``o3d.geometry.TriangleMesh``
        (empty when nothing was integrated). Triangles wind counter-clockwise seen from the
        observed (free-space) side, so their normals face the cameras that saw them."""
        o3d = self._o3d
        if self.active_blocks == 0:
            return o3d.geometry.TriangleMesh()
        mesh = self._grid.extract_triangle_mesh(weight_threshold=self._weight_threshold).to_legacy()
        if mesh.has_vertex_colors():
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0))
        return mesh

    def extract_point_cloud(self):
        """Surface points (one per zero crossing along the voxel edges), coloured, with normals."""
        o3d = self._o3d
        if self.active_blocks == 0:
            return o3d.geometry.PointCloud()
        cloud = self._grid.extract_point_cloud(weight_threshold=self._weight_threshold).to_legacy()
        if cloud.has_colors():
            cloud.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(cloud.colors), 0.0, 1.0))
        return cloud

    def export(self, out_dir: str | Path) -> TsdfExport:
        """Write ``mesh.ply`` (binary, coloured triangle mesh), ``mesh.obj`` (the same mesh, vertex
        colours as ``v x y z r g b``) and ``map.ply`` (coloured point cloud), each atomically."""
        o3d = self._o3d
        out_dir = Path(out_dir)
        mesh = self.extract_mesh()
        if len(mesh.triangles) == 0:
            raise TsdfError(
                f"{out_dir}: nothing to export, the TSDF volume has no surface "
                f"({self.stats.frames_integrated} frame(s) integrated, {self.stats.frames_without_depth} "
                f"without valid depth within {self.params.depth_max} m)"
            )
        cloud = self.extract_point_cloud()
        paths = {name: out_dir / name for name in ("mesh.ply", "mesh.obj", "map.ply")}
        for name in ("mesh.ply", "mesh.obj"):
            with atomic_path(paths[name], suffix=paths[name].suffix) as tmp:
                if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False):
                    raise TsdfError(f"{paths[name]}: Open3D could not write the mesh")
        with atomic_path(paths["map.ply"], suffix=".ply") as tmp:
            if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False):
                raise TsdfError(f"{paths['map.ply']}: Open3D could not write the point cloud")
        return TsdfExport(paths=paths, triangles=len(mesh.triangles), vertices=len(mesh.vertices),
                          points=len(cloud.points))

    # ------------------------------------------------------------------------------------------
    # introspection

    @property
    def keyframe_ids(self) -> list[Hashable]:
        return list(self._keyframes)

    def keyframe_pose(self, keyframe_id: Hashable) -> np.ndarray:
        try:
            return self._keyframes[keyframe_id].T_world_camera.copy()
        except KeyError:
            raise TsdfError(f"unknown keyframe id {keyframe_id!r}") from None

    @property
    def keyframe_bytes(self) -> int:
        """Bytes held by the stored keyframes' images (poses and bookkeeping not counted)."""
        return sum(kf.nbytes for kf in self._keyframes.values())

    @property
    def active_blocks(self) -> int:
        return int(self._grid.hashmap().size())

    @property
    def volume_bytes(self) -> int:
        """Bytes of voxel data allocated by the block grid (its capacity, not only active blocks)."""
        bytes_per_voxel = 4 * (1 + 1 + 3)  # float32 tsdf, weight, RGB
        return int(self._grid.hashmap().capacity()) * self.params.block_resolution ** 3 * bytes_per_voxel

    # ------------------------------------------------------------------------------------------
    # internals

    @property
    def _weight_threshold(self) -> float:
        # Open3D keeps voxels whose weight is strictly above the threshold; weights count frames.
        return self.params.min_observations - 0.5

    def _new_grid(self):
        o3d = self._o3d
        return o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3d.core.float32, o3d.core.float32, o3d.core.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=float(self.params.voxel_length),
            block_resolution=int(self.params.block_resolution),
            block_count=int(self.params.initial_blocks),
            device=o3d.core.Device("CPU:0"),
        )

    def _integrate_mm(self, grid, depth_mm: np.ndarray, rgb8: np.ndarray, T_world_camera: np.ndarray) -> None:
        o3d = self._o3d
        self.stats.frames_integrated += 1
        if not np.any((depth_mm > 0) & (depth_mm <= self.params.depth_max * 1000.0)):
            self.stats.frames_without_depth += 1  # Open3D aborts on a frame that touches no block
            return
        depth = o3d.t.geometry.Image(o3d.core.Tensor.from_numpy(depth_mm))
        color = o3d.t.geometry.Image(o3d.core.Tensor.from_numpy(rgb8))
        extrinsic = o3d.core.Tensor(se3.inv(T_world_camera), o3d.core.float64)  # T_camera_world
        p = self.params
        blocks = grid.compute_unique_block_coordinates(depth, self._K, extrinsic, 1000.0, p.depth_max,
                                                       self._trunc_multiplier)
        grid.integrate(blocks, depth, color, self._K, self._K, extrinsic, 1000.0, p.depth_max,
                       self._trunc_multiplier)

    def _check_pose(self, T: np.ndarray, what: str) -> np.ndarray:
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise TsdfError(f"{what}: T_world_camera must be 4x4, got shape {T.shape}")
        if not np.all(np.isfinite(T)):
            raise TsdfError(f"{what}: T_world_camera has non-finite entries")
        if not se3.is_rigid(T, atol=POSE_ROTATION_TOL):
            raise TsdfError(f"{what}: T_world_camera is not a rigid transform (rotation not in SO(3) "
                            f"within {POSE_ROTATION_TOL}, or last row not 0 0 0 1)")
        return T.copy()

    def _quantise_depth(self, depth_m: np.ndarray) -> np.ndarray:
        depth_m = np.asarray(depth_m)
        if depth_m.ndim != 2 or depth_m.shape != (self.intrinsics.height, self.intrinsics.width):
            raise TsdfError(f"depth image is {'x'.join(map(str, depth_m.shape[::-1]))} but the intrinsics are "
                            f"{self.intrinsics.width}x{self.intrinsics.height} (HxW float metres expected)")
        if not np.issubdtype(depth_m.dtype, np.floating):
            raise TsdfError(f"depth must be float metres, got {depth_m.dtype} (divide raw sensor depth by its scale)")
        with np.errstate(invalid="ignore", over="ignore"):
            mm = np.rint(depth_m * 1000.0)
            ok = np.isfinite(mm) & (mm > 0) & (mm <= _MAX_DEPTH_MM)
        return np.where(ok, mm, 0).astype(np.uint16)

    def _check_rgb(self, rgb: np.ndarray | None) -> np.ndarray:
        shape = (self.intrinsics.height, self.intrinsics.width, 3)
        if rgb is None:
            return np.full(shape, 160, dtype=np.uint8)
        rgb = np.asarray(rgb)
        if rgb.shape != shape:
            raise TsdfError(f"colour image has shape {rgb.shape}, expected {shape} (HxWx3 RGB matching the intrinsics)")
        if rgb.dtype != np.uint8:
            raise TsdfError(f"colour image must be uint8 RGB, got {rgb.dtype}")
        return np.ascontiguousarray(rgb)

    def _encode(self, T: np.ndarray, depth_mm: np.ndarray, rgb8: np.ndarray) -> _Keyframe:
        if self.params.keyframe_codec == "raw":
            return _Keyframe(T, depth_mm.copy(), rgb8.copy())
        import cv2

        ok_d, png = cv2.imencode(".png", depth_mm, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        ok_c, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR),
                                 [cv2.IMWRITE_JPEG_QUALITY, self.params.jpeg_quality])
        if not (ok_d and ok_c):  # pragma: no cover - OpenCV encodes any uint8/uint16 image
            raise TsdfError("could not encode a keyframe")
        return _Keyframe(T, png.tobytes(), jpg.tobytes())

    def _decode(self, kf: _Keyframe) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(kf.depth, np.ndarray):
            return kf.depth, kf.rgb
        import cv2

        depth = cv2.imdecode(np.frombuffer(kf.depth, np.uint8), cv2.IMREAD_UNCHANGED)
        bgr = cv2.imdecode(np.frombuffer(kf.rgb, np.uint8), cv2.IMREAD_COLOR)
        return depth, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
