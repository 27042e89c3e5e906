"""Moving points of a new scan, found against the recent scans' free space (the odometry's filter).

``map.visibility.odometry_filter``: a point of the new scan that lies where an earlier scan saw
*through* (its ray passed the point and hit something farther away) arrived there since, so it
is on a moving object; it is left out of the registration and of the odometry's local map.
One earlier scan sees only part of a mover free: where it saw the mover too, or something in
front of it, it says nothing. So the test asks several earlier scans, at the ages ``lags_s``
(0.2, 0.5, 1 and 2 s by default); on the 50 m world at 30% moving returns, with ground-truth
poses, one scan 0.5 s back flags 37% of the moving returns, the four together 70%, and each
flags fewer than 0.05% of the static returns.

``map.visibility.odometry_map_delay_s``: the odometry's local map matters more than the
registration (an oracle that keeps the labelled movers out of the local map only reaches 0.0118 m
ATE at 30%, out of the registration only 0.034 m, against 0.0438 m), and a scan's points can be
judged by the scans *after* it too, if it joins the map late: :class:`DelayedScans` holds each
scan ``delay_s``, then the points that the scans ``lags_s`` before it or up to the delay after it
saw through stay out (with ground-truth poses: 84% of the moving returns, 0.04% of the static).

The views are the scans' full-resolution range images (:class:`~flockmap.mapping.visibility.RangeImage`,
the map removal's test and margins) at the poses their scans entered the local map at, each made
when a test first asks for it. :class:`MoverGate` decides whether the tests run at all: a static
scene pays for one probe every half second.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from flockmap.mapping.visibility import RangeImage, VisibilityParams, seen_through_mask
from flockmap.registration.deskew import Sweep
from flockmap.registration.int_hash import KeySet
from flockmap.registration.voxel import voxel_keys


class RecentViews:
    """The range images of the recent scans (``horizon_s`` seconds of them), and the tests against them."""

    def __init__(self, lags_s: tuple[float, ...], params: VisibilityParams, horizon_s: float | None = None):
        if not lags_s or min(lags_s) <= 0:
            raise ValueError(f"lags_s must hold positive ages in seconds, got {lags_s}")
        self.lags_s = tuple(sorted(float(s) for s in lags_s))
        self.horizon_s = 1.5 * self.lags_s[-1] if horizon_s is None else float(horizon_s)
        self.params = dataclasses.replace(params, ground_test=False)  # measured: the bins add 0.1% recall
        # [t, T_world_sensor, image or None, (points, sweep) until the image is made], oldest first
        self._views: list[list] = []

    def __len__(self) -> int:
        return len(self._views)

    def views_around(self, t: float, offsets_s) -> list[tuple[np.ndarray, RangeImage]]:
        """Per offset (negative: before ``t``), the remembered scan whose time is nearest ``t + offset``
        on that side of ``t``, at least half the offset away; each scan once."""
        if not self._views:
            return []
        dt = np.array([v[0] for v in self._views]) - t
        chosen: list[int] = []
        for off in offsets_s:
            ok = np.flatnonzero(dt * np.sign(off) >= 0.5 * abs(off))
            if len(ok):
                i = int(ok[np.argmin(np.abs(dt[ok] - off))])
                if i not in chosen:
                    chosen.append(i)
        return [(self._views[i][1], self._image(i)) for i in chosen]

    def moving(self, points_world: np.ndarray, t: float, offsets_s=None) -> np.ndarray:
        """(N,) bool: the world points (taken at ``t``) that a scan at one of the offsets saw through
        (default: the earlier scans ``lags_s`` back)."""
        offsets = [-s for s in self.lags_s] if offsets_s is None else offsets_s
        views = self.views_around(t, offsets)
        if not views or len(points_world) == 0:
            return np.zeros(len(points_world), dtype=bool)
        return seen_through_mask(points_world, views, self.params)

    def around(self, t: float, window_s: float) -> list[tuple[np.ndarray, RangeImage]]:
        """The views of the remembered scans within ``window_s`` of ``t`` (before and after), but the
        scan at ``t`` itself."""
        return [(v[1], self._image(i)) for i, v in enumerate(self._views) if v[0] != t and abs(v[0] - t) <= window_s]

    def remember(self, t: float, T_world_sensor: np.ndarray, points_sensor: np.ndarray, sweep=None) -> None:
        """Keep this scan (at ``T_world_sensor``) as a view and forget those too old to be asked.
        ``sweep``: a deskewed sweep's :class:`~flockmap.registration.deskew.Sweep` (its rays'
        origins), or None. The range image is made when a test first asks the view: a static
        scene's scans are mostly never asked (:class:`MoverGate`). Until then the view keeps the
        points in float32, which is what the image is made from."""
        if sweep is not None:  # the image reads the times in float32 too
            sweep = Sweep(np.asarray(sweep.point_times, dtype=np.float32), sweep.origins)
        self._views.append([float(t), np.array(T_world_sensor, dtype=np.float64), None,
                            (np.asarray(points_sensor, dtype=np.float32), sweep)])
        while len(self._views) > 1 and self._views[0][0] < t - self.horizon_s:
            self._views.pop(0)

    def forget_unasked(self, before_t: float) -> None:
        """Forget the views older than ``before_t`` whose image no test has asked for (their points
        are the bulk of the memory: 1.5 MB a 125k-point scan, against 89 KB an image)."""
        self._views = [v for v in self._views if v[0] >= before_t or v[2] is not None]

    def _image(self, i: int) -> RangeImage:
        view = self._views[i]
        if view[2] is None:
            points, sweep = view[3]
            view[2], view[3] = RangeImage.from_points(points, self.params, sweep).widened(), None
        return view[2]

    def images_made(self) -> int:
        """How many of the remembered views have their range image (for tests and diagnostics)."""
        return sum(v[2] is not None for v in self._views)


class DelayedScans:
    """What waits ``delay_s`` for the scans after it (FIFO): scans before they join the odometry's
    local map, map keyframes before they join the voxel map."""

    def __init__(self, delay_s: float):
        self.delay_s = float(delay_s)
        self._pending: list[tuple[float, object, np.ndarray]] = []  # (t, a PreparedScan or a keyframe, T_world_sensor)

    def __len__(self) -> int:
        return len(self._pending)

    def push(self, t: float, scan, T_world_sensor: np.ndarray) -> None:
        self._pending.append((float(t), scan, np.array(T_world_sensor, dtype=np.float64)))

    def due(self, t_now: float) -> list[tuple[float, object, np.ndarray]]:
        """The scans at least ``delay_s`` old at ``t_now``, oldest first (removed from the queue)."""
        n = 0
        while n < len(self._pending) and t_now - self._pending[n][0] >= self.delay_s - 1e-9:
            n += 1
        out, self._pending = self._pending[:n], self._pending[n:]
        return out



class KeyframeJudge:
    """The points a keyframe brings to the map, judged by the scans around it (``scan_window_s``).

    The final removal asks only the keyframes' views (a scan every 2.5 m or so), and a pedestrian's
    trail beside a wall is seen through by few of them: on the 50 m world at 30% moving returns
    (seed 4), 19% of the pedestrians' mapped voxels survived it, against 4% of the cars'. Every
    scan is a view while it is recent (:class:`RecentViews`), so a keyframe waits until the scans
    ``scan_window_s`` after it have been taken, and the points that one of the scans within that
    window (before and after) saw through stay out of the map; the keyframe keeps them (the loop
    search and the ghost count see the keyframe as it was taken). Only the points in voxels that
    no admitted point holds yet are asked: the others cannot change the map, whose voxels keep
    their first point (31% of a keyframe's points at 30% moving returns, 22% on the static 150 m
    world). With the defaults (seeds 0-4 at 30%): ghosts 4.7 / 4.6 / 5.3 / 4.9 / 6.9% ->
    2.9 / 3.2 / 3.3 / 3.2 / 4.3%; a 2 s window gives 3.6 / 5.0% on seeds 2 / 4, 10 s 3.1 / 4.0%.
    A static world loses under 0.03% of its map voxels. The cost grows with the window: each
    asked point faces about ten views a second of it (a keyframe of the 150 m world: 3.2k points,
    99 views, 24 ms of one core).
    """

    def __init__(self, params: VisibilityParams, voxel_size: float):
        self.params = dataclasses.replace(params, ground_test=False)  # the scans' views carry no ground bins
        self.voxel_size = float(voxel_size)
        self._admitted = KeySet()  # voxels (front-end frame) that an admitted point holds

    def admit(self, points_world: np.ndarray, views: list[tuple[np.ndarray, RangeImage]]) -> np.ndarray:
        """(N,) bool: the points (in the views' world frame) that no view saw through; they are admitted."""
        keys = voxel_keys(points_world, self.voxel_size)
        keep = np.ones(len(points_world), dtype=bool)
        asked = np.flatnonzero(~self._admitted.contains(keys))
        if views and len(asked):
            keep[asked[seen_through_mask(points_world[asked], views, self.params)]] = False
        self._admitted.add(keys[keep])
        return keep


class MoverGate:
    """Whether the scene has moving objects now: the per-scan moving-point tests (the odometry's
    filter, the delayed local map, the keyframes' scan window and views) run only then.

    Every ``probe_s`` seconds, the scan's registered points (at its registered pose) are tested
    against the scan ``probe_s`` before it; when at least ``threshold`` of them lie where that scan
    saw through, movers are about, and the gate stays open ``hold_s`` past that probe. A static
    scene thus pays one range image and one test of the registered points per probe, not the
    images of every scan and the tests of every scan and keyframe (the motion-distorted 100 m
    world: 12.4 against 21.9 ms a scan). Measured (the 0.5 s view, fraction of a scan's registered
    points flagged): static worlds p99 0.3%, max 1.0%; 30% moving returns min 1.2%, median 4.3%;
    2% (six movers in the 50 m world) above 0.5% in 39% of the scans. Until the first probe (a scan
    with one ``probe_s / 2`` older) nothing is known, and the gate is open; once it is made, its
    verdict also covers the time before it, as each probe's covers the time after it until the
    next, so a test that waited since the start (a delayed insertion, a keyframe's scan window)
    runs only if that probe or a later one saw movers. A view asked later (the
    gate opened) has its image made then, so the scans and keyframes still waiting are judged as
    if it had been open all along; the caller may forget the unasked views the odometry's tests
    no longer need while it is shut (:meth:`RecentViews.forget_unasked`), and then the keyframes
    waiting are judged by the views there are.

    ``lone_hold_s`` (``map.visibility.movers_lone_hold_s``, 2 s): a positive probe whose
    predecessor was not positive holds the gate open only that long; the next positive one, in a
    row, holds it ``hold_s``. A static world's false positives are lone spikes: on the motion-
    distorted 150 m world (seed 1) one probe of 388 saw 0.69% (a vertical strip of 29 points
    0-4.5 m high, 24 m from the view: a corner seen past), its neighbours 0.17, 0 and 0%, and it
    held the gate open for 100 frames, which took 23-30 ms each against 12-14 ms before it (and
    15-17 ms in the 34 s after, the keyframes judged then). The largest probes of the motion-
    distorted 100 m world, the plain 150 m world and the 50 m world were 0.29, 0.22 and 0.19%,
    also alone. Movers mostly persist from one probe to the next, and where every probe is
    positive (the 30% worlds) the gate is the one ``lone_hold_s = hold_s`` gives; but a car
    driving away ahead hides its own trail from the probe after the one that saw it arrive
    (``tests/test_moving_points.py``: 0.74%, then 0.29, 0.27, 0.38% against a 0.3% static floor),
    so a lone probe still opens it, for a shorter spell.
    """

    def __init__(self, probe_s: float, threshold: float, hold_s: float, lone_hold_s: float | None = None):
        self.probe_s, self.threshold, self.hold_s = float(probe_s), float(threshold), float(hold_s)
        self.lone_hold_s = self.hold_s if lone_hold_s is None else min(float(lone_hold_s), self.hold_s)
        self._last_positive = -np.inf  # the last positive probe
        self._last_confirmed = -np.inf  # the last positive probe right after a positive one
        self._last_probe = -np.inf
        self._previous_positive = False
        self.probes = 0
        self.positive = 0

    def probe_due(self, t: float) -> bool:
        return t - self._last_probe >= self.probe_s - 1e-9

    def observe(self, t: float, flagged_fraction: float) -> None:
        """One probe at ``t``: the fraction of the scan's points a ``probe_s`` older scan saw through."""
        self._last_probe = t
        self.probes += 1
        positive = flagged_fraction >= self.threshold
        if positive:
            self.positive += 1
            self._last_positive = t
            if self._previous_positive:
                self._last_confirmed = t
        self._previous_positive = positive

    def open(self, t: float) -> bool:
        """Open at ``t`` (now, or a time since which something waited): before any probe, always
        (nothing is known); after, when a positive probe's ``hold_s`` reaches past ``t``, so the
        spell has been open at some time since ``t`` and what waited is judged whatever ``hold_s``
        is. A first probe that saw nothing closes the time before it too. A positive probe holds it
        ``hold_s`` when the probe before it was positive too, else ``lone_hold_s``."""
        return (self.probes == 0 or t <= self._last_confirmed + self.hold_s
                or t <= self._last_positive + self.lone_hold_s)
