"""``KeyframeMap``: what the LiDAR mapper's map keyframes build, off the front end's path.

The front end (:class:`flockmap.mappers.lidar.LidarMapper`) decides which scans are map keyframes;
everything a keyframe then does is here: the back end's keyframe (loop search, PSO->ICP
verification, the gtsam graph; :mod:`flockmap.mapping.backend`), the voxel map, the keyframe's view
for the final seen-through removal, and the admission of its points once the scans around it have
judged them (:class:`~flockmap.mapping.moving_points.KeyframeJudge`). Nothing here feeds the front
end back, so the mapper runs it on a background thread (:mod:`flockmap.mapping.background`) that
takes the calls in order: every result is the same as inline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockmap.geometry import se3
from flockmap.mapping.backend import BackendParams, LoopClosingBackend
from flockmap.mapping.moving_points import KeyframeJudge, MoverGate
from flockmap.mapping.visibility import RangeImage, VisibilityParams, seen_through_mask
from flockmap.mapping.voxel_map import VoxelMap
from flockmap.registration.deskew import Sweep


@dataclass
class MapCounts:
    """The map's share of :class:`flockmap.mappers.lidar.FrameStats` (same names)."""

    map_rebuilds: int = 0  # loops during the run that made the voxel map stale (rebuilt when read; final not counted)
    scan_window_removed: int = 0  # keyframe points kept out of the map: a scan near them in time saw through them
    seen_through_removed: int = 0  # map points the last map build removed as seen through (moving objects)


class KeyframeMap:
    """The map keyframes' work. ``backend``: the loop-closing back end's parameters, or None (a scan
    joins the voxel map at its front-end pose). ``num_threads``: the final removal's threads."""

    def __init__(self, voxel_size: float, visibility: VisibilityParams, backend: BackendParams | None,
                 num_threads: int = 1):
        self.visibility = visibility
        self.vmap = VoxelMap(voxel_size)
        self.backend = LoopClosingBackend(backend) if backend is not None else None
        self.judge = KeyframeJudge(visibility, voxel_size)
        self.judging = visibility.enabled and visibility.scan_window_s > 0  # keyframes wait for the scans around them
        self.num_threads = int(num_threads)
        self.counts = MapCounts()
        self.stale = False  # a loop closure moved keyframes: rebuild the voxel map before reading it
        # (time, view) per map keyframe, with visibility removal; a view taken before the first probe
        # holds its scan (points, sweep) instead, imaged only if the final removal asks for it
        self.views: list[tuple[float, RangeImage | tuple] | None] = []
        self.view_poses: list[np.ndarray] = []  # without a back end: the poses they entered the map at

    # ------------------------------------------------------------------------------ keyframes
    def add_scan(self, points_sensor: np.ndarray, T_world_sensor: np.ndarray, sweep: Sweep | None,
                 view: tuple[float, bool] | None) -> None:
        """Without a back end: the scan's view (``view``: see :meth:`_add_view`), and the scan into the
        voxel map at its pose (at once, or after the scans around it: :meth:`admit`)."""
        if not self.judging:
            self.vmap.integrate(se3.transform_points(T_world_sensor, points_sensor))
        self._add_view(points_sensor, sweep, view, T_world_sensor)

    def add_keyframe(self, frame_index: int, points_sensor: np.ndarray, T_world_sensor: np.ndarray,
                     sweep: Sweep | None, view: tuple[float, bool] | None) -> None:
        backend = self.backend
        closed = backend.add_keyframe(frame_index, T_world_sensor, points_sensor)
        key = len(backend.keyframes) - 1
        self._add_view(points_sensor, sweep, view)
        if not self.judging:
            self._map_keyframe(key)
        if closed and backend.map_needs_rebuild:
            # The voxel map is stale: rebuilt from the graph when next read (points) or at the end,
            # not now (nothing in the run reads it, and every rebuild is the whole map's visibility
            # removal); the staleness bookkeeping goes on as if it were rebuilt now.
            self.stale = True
            backend.mark_map_rebuilt()
            self.counts.map_rebuilds += 1

    def admit(self, payload, T_local: np.ndarray, views) -> None:
        """A keyframe (its key; without a back end, its points and map pose) into the voxel map,
        without the points that one of ``views`` saw through."""
        if self.backend is None:
            points_sensor, T = payload
            keep = self.judge.admit(se3.transform_points(T_local, points_sensor), views)
            self.counts.scan_window_removed += int(len(keep) - keep.sum())
            self.vmap.integrate(se3.transform_points(T, points_sensor[keep]))
            return
        kf = self.backend.keyframes[payload]
        keep = self.judge.admit(se3.transform_points(T_local, kf.points), views)
        if not keep.all():
            kf.seen_through = np.flatnonzero(~keep).astype(np.int32)
            self.counts.scan_window_removed += len(kf.seen_through)
        self._map_keyframe(payload, keep)

    def _map_keyframe(self, key: int, keep: np.ndarray | None = None) -> None:
        """Back-end keyframe ``key`` (its points where ``keep``; None: all) into the voxel map at its
        graph pose, unless the map is stale (then the rebuild takes it)."""
        backend = self.backend
        backend.keyframes[key].admitted = True
        if not self.stale:
            points = backend.keyframe_points_world(key)
            self.vmap.integrate(points if keep is None else points[keep])
        backend.mark_keyframe_mapped(key)

    def _add_view(self, points_sensor: np.ndarray, sweep: Sweep | None, view: tuple[float, bool] | None,
                  T_world_sensor: np.ndarray | None = None) -> None:
        """The map keyframe's view for the final seen-through removal. ``view``: (its time, whether
        no probe had given a verdict yet), or None (no view: the keyframe came while no movers
        were about)."""
        if not self.visibility.enabled:
            return
        if view is None:
            self.views.append(None)
        elif view[1]:
            # taken before the first probe's verdict: the view is used only if a probe at some time
            # sees movers (:meth:`_remove_seen_through`), so its image waits until asked (a static
            # scene's first keyframes never are: KITTI's 125k-point scans, 9 ms each on the busy
            # worker). Only these wait: they are few (the first probe comes within probe_s), and a
            # 125k-point scan's points are 3 MB against its image's 89 KB
            self.views.append((view[0], (points_sensor, sweep)))
        else:
            self.views.append((view[0], RangeImage.from_points(points_sensor, self.visibility, sweep)))
        if T_world_sensor is not None:
            self.view_poses.append(T_world_sensor.copy())

    # ------------------------------------------------------------------------------ the map
    def _movers(self, gate: MoverGate, t: float) -> bool:
        return not self.visibility.movers_gate or gate.open(t)

    def _remove_seen_through(self, gate: MoverGate) -> None:
        """Drop the map points some keyframe's scan saw through (:mod:`flockmap.mapping.visibility`):
        the views of the keyframes taken while ``gate`` was open at some time since (a view made
        before the first probe, which then saw no movers, nor any later one, goes unused)."""
        if not self.visibility.enabled:
            return
        used = []
        for i, v in enumerate(self.views):
            if v is None or not self._movers(gate, v[0]):
                continue
            if not isinstance(v[1], RangeImage):  # taken before the first probe: imaged now
                v = self.views[i] = (v[0], RangeImage.from_points(v[1][0], self.visibility, v[1][1]))
            used.append((i, v[1]))
        if not used:
            return
        if self.backend is not None:
            views = [(self.backend.graph.pose(self.backend.keyframes[i].key), image) for i, image in used]
        else:
            views = [(self.view_poses[i], image) for i, image in used]
        removed = seen_through_mask(self.vmap.points, views, self.visibility, num_threads=self.num_threads)
        self.counts.seen_through_removed = int(removed.sum())
        self.vmap = self.vmap.subset(~removed)

    def _rebuild(self, gate: MoverGate) -> None:
        """The voxel map from every keyframe at the graph's current poses, without what was seen through."""
        self.vmap = VoxelMap(self.vmap.voxels.voxel_size)
        for chunk in self.backend.map_chunks(admitted=True):  # a few keyframes at a time: the peak stays the map's
            self.vmap.integrate(chunk)
        self._remove_seen_through(gate)
        self.backend.mark_map_rebuilt()
        self.stale = False

    def points(self, gate: MoverGate) -> np.ndarray:
        """(N, 3) world points of the voxel map as it stands (rebuilt at the graph's current poses
        first when a loop closure made it stale)."""
        if self.stale:
            self._rebuild(gate)
        return self.vmap.points

    def finish(self, poses_odom: np.ndarray, gate: MoverGate) -> np.ndarray | None:
        """The end of the run: the graph optimised once more and the map at its poses, without what
        was seen through. Returns every frame's optimised pose (``reanchor`` of the front end's
        ``poses_odom``), or None without a back end."""
        poses = None
        if self.backend is not None:
            self.backend.finish()
            poses = self.backend.reanchor(poses_odom)
            if self.stale or not self.backend.map_is_current:
                self._rebuild(gate)  # the keyframes at their optimised poses
            else:
                self._remove_seen_through(gate)  # no loop moved them: the map as built is the rebuilt one
        else:
            self._remove_seen_through(gate)
        return poses
