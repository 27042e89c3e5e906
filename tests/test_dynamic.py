"""Dynamic scenes: the simulator's movers and labels, visibility-based removal, ghost_fraction."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from fingerprint import assert_fingerprint
from flockmap.cli import main
from flockmap.config import load_config
from flockmap.geometry import se3
from flockmap.mapping.visibility import RangeImage, VisibilityParams, seen_through_mask
from flockmap.simulator import simulate
from flockmap.simulator.writer import read_scan

SEED = 3
FRAMES = 40
TARGET = 0.3
# every file of `flockmap simulate --seed 3 --frames 3` as main's code before moving objects
# existed wrote it: a static run must keep it (tests/fingerprint.py: sha256 per file; the scans,
# whose last float32 bits the raycaster rounds differently by CPU, by point count and range sum)
STATIC_FINGERPRINT = {
    "groundtruth.txt": "d87cc6c874cd0d19615d499d10579d8e6a3e9abf5159675a8be0186c6834835c",
    "imu.csv": "809ace73714c15c4d9e2f9ebf0bd8dd9778cc406591d10c6c06b9d6514fe3174",
    "meta.yaml": "d73ea65c2a8d8b6ab39a0d700c7fca078a5fc40e7a1668760c62b4a949e0f360",
    "scans/000000.bin": [27720, 227637.5467],
    "scans/000001.bin": [27720, 227641.3472],
    "scans/000002.bin": [27720, 227642.5907],
    "times.txt": "56db5f2de9854ecaec6fd26a3048f91e19e377ee8a16dc05dfe0a5725e789ea0",
    "world.ply": "7f59a96b68cbbfea1a4fe00b7bf34e207c69a6534467d9b8a64b909d21c2d807",
}


@pytest.fixture(scope="module")
def dyn_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dyn") / "sim"
    cfg = load_config(overrides={"simulator": {"seed": SEED, "dynamic": TARGET}}).simulator
    simulate(cfg, out, max_frames=FRAMES, progress=False)
    return out


def test_static_simulation_is_byte_identical(tmp_path):
    out = tmp_path / "static"
    assert main(["simulate", "--seed", "3", "--frames", "3", "--out", str(out), "--no-progress"]) == 0
    assert not (out / "dynamic").exists()
    assert_fingerprint(out, STATIC_FINGERPRINT)


def _tracks(path: Path) -> dict[tuple[float, int], tuple]:
    rows = {}
    for line in path.read_text().splitlines()[1:]:
        t, i, kind, x, y, z, yaw, L, W, H = line.split(",")
        rows[(round(float(t), 6), int(i))] = (kind, float(x), float(y), float(yaw), float(L), float(W), float(H))
    return rows


def test_labels_lie_on_the_movers_at_scan_time(dyn_dir):
    import yaml

    meta = yaml.safe_load((dyn_dir / "meta.yaml").read_text())
    # about F of the returns: calibrated over the whole tour, measured here over its first scans
    assert abs(meta["dynamic_fraction"] - TARGET) < 0.12
    assert meta["movers"]["cars"] > 0 and meta["movers"]["pedestrians"] > 0
    times = np.loadtxt(dyn_dir / "times.txt")
    gt = np.loadtxt(dyn_dir / "groundtruth.txt", comments="#")
    tracks = _tracks(dyn_dir / "dynamic" / "tracks.csv")
    on_movers = 0
    for k in (5, 20, 39):
        scan = read_scan(dyn_dir / "scans" / f"{k:06d}.bin")
        labels = np.load(dyn_dir / "dynamic" / "labels" / f"{k:06d}.npy")
        assert labels.shape == (len(scan),)
        T_world_lidar = se3.from_quat_translation(gt[k, 4:8], gt[k, 1:4])
        world = se3.transform_points(T_world_lidar, scan[:, :3].astype(np.float64))
        ids = np.unique(labels[labels >= 0])
        inside_any = np.zeros(len(world), dtype=bool)
        for i in {key[1] for key in tracks}:
            kind, x, y, yaw, L, W, H = tracks[(round(float(times[k]), 6), i)]
            if i not in ids and np.hypot(x - T_world_lidar[0, 3], y - T_world_lidar[1, 3]) > 30.0:
                continue  # the inside check covers the movers near the sensor
            c, s = np.cos(yaw), np.sin(yaw)
            d = world[:, :2] - (x, y)
            local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], world[:, 2]])
            if kind == "car":
                ext = np.array([L / 2, W / 2])
                gap = np.abs(local[:, :2]) - ext  # <= 0 inside the outline
                to_face = np.minimum(np.min(np.abs(gap), axis=1), np.abs(local[:, 2] - H))
                within = np.all(gap < 0.1, axis=1) & (local[:, 2] > -0.1) & (local[:, 2] < H + 0.1)
                deep = np.all(gap < -0.15, axis=1) & (local[:, 2] > 0.15) & (local[:, 2] < H - 0.15)
            else:
                rad = np.linalg.norm(local[:, :2], axis=1)
                to_face = np.minimum(np.abs(rad - L / 2), np.abs(local[:, 2] - H))
                within = (rad < L / 2 + 0.1) & (local[:, 2] > -0.1) & (local[:, 2] < H + 0.1)
                deep = (rad < L / 2 - 0.15) & (local[:, 2] > 0.15) & (local[:, 2] < H - 0.15)
            mine = labels == i
            if i in ids:  # every labelled return lies on its mover's surface at the scan's time
                assert within[mine].all() and (to_face[mine] < 0.1).all(), (k, i, kind)
            inside_any |= deep
        on_movers += int((labels >= 0).sum())
        # no static return lies inside a mover (the static world behind it is occluded)
        assert not (inside_any & (labels < 0)).any()
    assert on_movers > 1000


def test_tracks_have_plausible_speeds(dyn_dir):
    tracks = _tracks(dyn_dir / "dynamic" / "tracks.csv")
    times = sorted({t for t, _ in tracks})
    for i in sorted({i for _, i in tracks})[:60]:
        xy = np.array([tracks[(t, i)][1:3] for t in times])
        kind = tracks[(times[0], i)][0]
        v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(times)
        v = np.median(v)  # a car's corner and a pedestrian's turn-around make one odd step
        lo, hi = (5.0, 12.0) if kind == "car" else (1.0, 1.5)
        assert lo - 1e-6 <= v <= hi + 1e-6, (i, kind, v)


def _plane(x0: float, ys: np.ndarray, zs: np.ndarray) -> np.ndarray:
    y, z = np.meshgrid(ys, zs)
    return np.column_stack([np.full(y.size, x0), y.ravel(), z.ravel()])


def _car_scene():
    """(wall, car, pole, the wall's part behind the car, ground, the ground's part behind the car),
    sensor frame of keyframe 0: a wall 20 m ahead, a car's rear face 8 m ahead, a thin pole."""
    wall = _plane(20.0, np.arange(-8.0, 8.0, 0.1), np.arange(-1.5, 3.0, 0.1))
    car = _plane(8.0, np.arange(-1.0, 1.0, 0.05), np.arange(-1.2, 0.0, 0.05))  # its rear face, sensor frame
    pole = _plane(12.0, np.array([3.0, 3.02]), np.arange(-1.5, 3.0, 0.05))  # thin, beside the trail
    shadow = (np.abs(wall[:, 1]) < 2.6) & (wall[:, 2] < 0.2)  # wall behind the car: unseen from kf 0
    gx, gy = np.meshgrid(np.arange(2.0, 20.0, 0.1), np.arange(-8.0, 8.0, 0.1))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.8)])
    g_shadow = (ground[:, 0] > 8.0) & (np.abs(ground[:, 1]) < 1.2 * ground[:, 0] / 8.0)  # behind the car
    return wall, car, pole, shadow, ground, g_shadow


def test_removal_deletes_a_trail_seen_through_and_keeps_the_wall():
    """A wall 20 m ahead; a car stood 8 m ahead when keyframe 0 was taken and has gone when
    keyframe 1 (0.5 m farther back) looks: its points go, the wall's and a pole's stay."""
    p = VisibilityParams()
    wall, car, pole, shadow, ground, g_shadow = _car_scene()
    T0 = np.eye(4)
    T1 = se3.make_T(t=(-0.5, 0.0, 0.0))
    scan0 = np.concatenate([wall[~shadow], ground[~g_shadow], car, pole])
    scan1 = se3.transform_points(se3.inv(T1), np.concatenate([wall, ground, pole]))
    views = [(T0, RangeImage.from_points(scan0, p)), (T1, RangeImage.from_points(scan1, p))]
    map_points = scan0
    removed = seen_through_mask(map_points, views, p)
    n_static, n_car = int((~shadow).sum()) + int((~g_shadow).sum()), len(car)
    assert not removed[:n_static].any()  # the wall and the ground stay
    assert removed[n_static:n_static + n_car].mean() > 0.95  # the trail goes
    assert not removed[n_static + n_car:].any()  # the pole stays
    # without the later view nothing is seen through
    assert not seen_through_mask(map_points, views[:1], p).any()


def test_keyframe_judge_keeps_out_what_a_later_scan_saw_through_and_asks_only_new_voxels():
    """The scene above, judged at admission: the car that the keyframe saw and the scan after it
    saw through stays out of the map, the wall, the ground and the pole go in. A point in a voxel
    that an admitted point holds is not asked (it cannot change the map), even where seen through."""
    from flockmap.mapping.moving_points import KeyframeJudge

    p = VisibilityParams()
    wall, car, pole, shadow, ground, g_shadow = _car_scene()
    T1 = se3.make_T(t=(-0.5, 0.0, 0.0))
    keyframe = np.concatenate([wall[~shadow], ground[~g_shadow], car, pole])
    later = (T1, RangeImage.from_points(se3.transform_points(se3.inv(T1), np.concatenate([wall, ground, pole])), p))
    n_wall, n_car = int((~shadow).sum()) + int((~g_shadow).sum()), len(car)

    judge = KeyframeJudge(p, voxel_size=0.2)
    keep = judge.admit(keyframe, [later])
    assert keep[:n_wall].all() and keep[n_wall + n_car:].all()  # the wall, the ground and the pole go in
    assert (~keep[n_wall:n_wall + n_car]).mean() > 0.95  # the car stays out
    assert judge.admit(keyframe, []).all()  # no view: nothing is seen through

    first = KeyframeJudge(p, voxel_size=0.2)
    assert first.admit(car, []).all()  # the car's voxels admitted (no later scan yet)
    assert first.admit(car, [later]).all()  # asked again in the same voxels: not asked, kept


@pytest.mark.parametrize("backend", [True, False], ids=["keyframes", "no-backend"])
def test_the_scan_window_removes_ghosts_and_leaves_the_trajectory(dyn_dir, backend):
    """``map.visibility.scan_window_s``: the map keyframes wait for the scans around them, which
    keep the points they saw through out of the map. The map feeds nothing back to the front end,
    so the trajectory is the same to the bit; the movers the map took (integrated) are the same,
    and fewer of them survive (40 scans, 30% moving returns)."""
    from flockmap.datasets.registry import open_dataset
    from flockmap.pipeline import run_dataset

    runs = {}
    for window in (0.0, 2.0):
        cfg = load_config(overrides={"backend": {"enabled": backend}, "odometry": {"num_threads": 1},
                                     "map": {"visibility": {"scan_window_s": window}}})
        runs[window] = run_dataset(open_dataset(dyn_dir, cfg.dataset), cfg, progress=False)
    before, after = runs[0.0], runs[2.0]
    np.testing.assert_array_equal(before.trajectory.poses, after.trajectory.poses)
    assert before.stats.scan_window_removed == 0 and after.stats.scan_window_removed > 100, after.stats
    g0, g1 = before.ghosts, after.ghosts
    assert g0["integrated_voxels"] == g1["integrated_voxels"] > 100
    assert g1["surviving_voxels"] < 0.8 * g0["surviving_voxels"], (g0, g1)
    assert len(after.voxel_map) < len(before.voxel_map)


@pytest.fixture(scope="module")
def static_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("static") / "sim"
    simulate(load_config(overrides={"simulator": {"seed": SEED}}).simulator, out, max_frames=FRAMES, progress=False)
    return out


def test_the_mover_gate_closes_in_a_static_scene_and_stays_open_among_movers(dyn_dir, static_dir):
    """``map.visibility.movers_gate``: the probe (the registered points against the scan 0.5 s
    older) finds nothing in the static world, so no scan or keyframe is tested after the first
    probe, nor any whose tests waited since before it, and no keyframe view is made; the trajectory is the ungated run's within a millimetre.
    Among movers (30% of the returns) it opens at the first probe and stays open: the run is the
    ungated one to the bit."""
    from flockmap.datasets.registry import open_dataset
    from flockmap.pipeline import run_dataset

    def run(data, gate):
        cfg = load_config(overrides={"odometry": {"num_threads": 1}, "map": {"visibility": {"movers_gate": gate}}})
        return run_dataset(open_dataset(data, cfg.dataset), cfg, progress=False)

    gated, always = run(static_dir, True), run(static_dir, False)
    assert gated.stats.movers_frames <= 4 and always.stats.movers_frames == FRAMES, gated.stats
    # the first probe's verdict covers the scans before it: their delayed tests and their keyframes'
    # scan window do not run (the ungated run takes a few static points out)
    assert gated.stats.moving_points_unmapped == 0 and gated.stats.scan_window_removed == 0, gated.stats
    assert gated.stats.seen_through_removed == 0, gated.stats  # nor are the first keyframes' views used
    assert always.stats.moving_points_unmapped > 0, always.stats
    trans = [se3.pose_error(a, b)[0] for a, b in zip(gated.trajectory.poses, always.trajectory.poses)]
    assert max(trans) < 1e-3, max(trans)
    # the same map, within the few points the tests take from a static world either way
    assert abs(len(gated.voxel_map) - len(always.voxel_map)) <= 0.001 * len(always.voxel_map)

    gated, always = run(dyn_dir, True), run(dyn_dir, False)
    assert gated.stats.movers_frames == FRAMES
    np.testing.assert_array_equal(gated.trajectory.poses, always.trajectory.poses)
    assert gated.ghosts == always.ghosts and len(gated.voxel_map) == len(always.voxel_map)


def test_the_mover_gate_opens_when_movers_arrive_in_a_static_scene(dyn_dir, static_dir):
    """The static world's first 20 scans, then the same tour's scans with movers (30% of the
    returns) from scan 20 on: the gate shuts after the first probe and opens at the first probe
    that sees them, so the filter and the delayed insertion take moving points out from then on."""
    import dataclasses

    from flockmap.datasets.base import DerivedDataset
    from flockmap.datasets.registry import open_dataset
    from flockmap.pipeline import run_dataset

    cfg = load_config(overrides={"odometry": {"num_threads": 1}})
    static = list(open_dataset(static_dir, cfg.dataset))
    dynamic = list(open_dataset(dyn_dir, cfg.dataset))
    assert [f.timestamp for f in static] == [f.timestamp for f in dynamic]
    frames = static[:20] + [dataclasses.replace(f, dynamic=None) for f in dynamic[20:]]
    res = run_dataset(DerivedDataset.from_frames(open_dataset(static_dir, cfg.dataset).info, frames), cfg, progress=False)
    st = res.stats
    # open for the first 4 scans, shut, open again within a probe (0.5 s) of the movers' arrival
    assert 4 + 15 <= st.movers_frames <= 4 + 20, st.movers_frames
    assert st.moving_points_dropped > 100 and st.moving_points_unmapped > 100, st


def test_cli_run_on_a_dynamic_simulation_reports_ghost_fraction(dyn_dir, tmp_path):
    out = tmp_path / "run"
    assert main(["run", str(dyn_dir), "--out", str(out), "--no-progress", "--no-snapshot"]) == 0
    report = json.loads((out / "report.json").read_text())
    m = report["map"]
    assert m["integrated_voxels"] > 100
    assert 0.0 <= m["ghost_fraction"] < 1.0  # some trails were seen through in 4 s
    assert m["surviving_voxels"] == round(m["ghost_fraction"] * m["integrated_voxels"])
    assert m["seen_through_removed"] > 0 and m["scan_window_removed"] > 0
    assert m["movers_frames"] == FRAMES  # the mover gate was open throughout
    odo = report["odometry"]
    assert odo["moving_points_dropped"] > 100 and odo["moving_points_unmapped"] > 100, odo
    assert odo["scan_voxel_m"] == 0.5  # the simulated scans keep under odometry.max_points at voxel_size


def test_ground_test_removes_a_low_trail_over_bare_ground_and_keeps_a_wall_foot():
    """The low part (0.15-0.5 m) of a pedestrian that has walked away sit right above the ground, where the
    eroded range image reads the ground's nearer return: only the bare-ground bins remove them.
    The foot of a wall (seen by the later scan too) and the ground itself stay."""
    p = VisibilityParams()
    gx, gy = np.meshgrid(np.arange(2.0, 25.0, 0.2), np.arange(-8.0, 8.0, 0.2))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.8)])
    wall = _plane(25.0, np.arange(-8.0, 8.0, 0.1), np.arange(-1.8, 1.0, 0.1))
    a = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    ped = np.concatenate([np.column_stack([10.0 + 0.3 * np.cos(a), 3.0 + 0.3 * np.sin(a), np.full(24, z)])
                          for z in np.arange(-1.65, -1.3, 0.05)])  # 0.15-0.5 m up
    later = [(np.eye(4), RangeImage.from_points(np.concatenate([ground, wall]), p))]
    pts = np.concatenate([ground[::5], wall[wall[:, 2] < -1.2], ped])
    n_static = len(ground[::5]) + int((wall[:, 2] < -1.2).sum())
    removed = seen_through_mask(pts, later, p)
    assert not removed[:n_static].any()
    assert removed[n_static:].mean() > 0.9
    off = VisibilityParams(ground_test=False)
    later_off = [(np.eye(4), RangeImage.from_points(np.concatenate([ground, wall]), off))]
    # the range test alone misses much of it (the lowest layers most)
    assert seen_through_mask(pts, later_off, off)[n_static:].mean() < removed[n_static:].mean() - 0.3


@pytest.mark.parametrize("direct_points", [0, 10**9], ids=["grid", "direct"])
def test_grid_indexed_removal_equals_every_view_against_every_point(monkeypatch, direct_points):
    """The cell index only narrows which points a view tests: the verdict is the one of testing
    each view against the whole map (views scattered over 300 m, points out to 60 m from them,
    some on the 40 m boundary), with the grid and without it (few points)."""
    from flockmap.mapping import visibility

    monkeypatch.setattr(visibility, "_DIRECT_POINTS", direct_points)
    p = VisibilityParams()
    rng = np.random.default_rng(3)
    views, pts = [], []
    for _ in range(12):
        T = se3.make_T(se3.so3_exp(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])), np.array([*rng.uniform(-150, 150, 2), 0.0]))
        scan = rng.normal(size=(4000, 3)) * (15.0, 15.0, 1.0)
        views.append((T, RangeImage.from_points(scan, p)))
        d = rng.normal(size=(3000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = np.concatenate([rng.uniform(1.0, 60.0, 2900), np.full(100, p.max_range)])
        pts.append(T[:3, 3] + d * r[:, None] * (1.0, 1.0, 0.1))
    pts = np.concatenate(pts)
    brute = np.zeros(len(pts), dtype=bool)
    for T, image in views:
        near = np.sum((pts - T[:3, 3]) ** 2, axis=1) <= p.max_range ** 2
        brute[np.flatnonzero(near)[_reference_seen_through(image, se3.transform_points(se3.inv(T), pts[near]), p)]] = True
    assert brute.sum() > 100
    np.testing.assert_array_equal(seen_through_mask(pts, views, p), brute)


def _reference_image(points_sensor, p):
    """The range image by its definition, in plain numpy (np.minimum.at, scipy's minimum filter),
    in the float32 arithmetic the compiled loops keep (the simulator's rays lie on pixel edges)."""
    from scipy.ndimage import minimum_filter

    az_res, el_res = np.radians(p.azimuth_res_deg), np.radians(p.elevation_res_deg)
    cols = int(np.ceil(2 * np.pi / az_res))
    pts = np.asarray(points_sensor, dtype=np.float32)
    r = np.sqrt(pts[:, 0] ** 2 + pts[:, 1] ** 2 + pts[:, 2] ** 2)
    pts, r = pts[r > 0], r[r > 0]
    az = np.arctan2(pts[:, 1], pts[:, 0])
    az[az < 0] += 2 * np.pi
    el = np.arcsin(np.clip(pts[:, 2] / r, -1, 1))
    el0 = float(el.min())
    rows = int(np.floor((el.max() - el0) / el_res)) + 1
    row = np.clip(np.floor((el - el0) / el_res).astype(int), 0, rows - 1)
    col = np.floor(az / az_res).astype(int) % cols
    img = np.full(rows * cols, np.inf, dtype=np.float32)
    np.minimum.at(img, row * cols + col, r)
    img = minimum_filter(img.reshape(rows, cols), size=p.window, mode=("constant", "wrap"), cval=np.inf)
    return img.astype(np.float16), el0


def _reference_seen_through(image, local, p):
    """The range test and the ground test of :mod:`flockmap.mapping.visibility`, in plain numpy."""
    r = np.linalg.norm(local, axis=1)
    az = np.mod(np.arctan2(local[:, 1], local[:, 0]), 2 * np.pi)
    el = np.arcsin(np.clip(local[:, 2] / np.maximum(r, 1e-12), -1, 1))
    rows, cols = image.ranges.shape
    row = np.floor((el - image.el0) / image.el_res).astype(int)
    ok = (row >= 0) & (row < rows) & (r >= p.min_range) & (r <= p.max_range)
    measured = np.full(len(r), np.inf)
    measured[ok] = image.ranges[row[ok], np.floor(az[ok] / image.az_res).astype(int) % cols]
    out = ok & np.isfinite(measured) & (measured > r + p.margin_m + p.margin_frac * r)
    if image.ground is not None:
        _, rings, sectors = image.ground.shape
        rho = np.hypot(local[:, 0], local[:, 1])
        ring = np.floor(rho / p.bin_range_m).astype(int)
        inside = (rho >= p.min_range) & (ring < rings) & (r <= p.max_range)
        sector = np.floor(az / np.radians(p.bin_azimuth_deg)).astype(int) % sectors
        lo = np.where(inside, image.ground[0][np.minimum(ring, rings - 1), sector], np.nan)
        hi = np.where(inside, image.ground[1][np.minimum(ring, rings - 1), sector], np.nan)
        with np.errstate(invalid="ignore"):
            out |= inside & (local[:, 2] > hi + p.ground_margin_m) & (local[:, 2] < lo + p.low_height_m)
    return out


def test_range_image_holds_the_nearest_return_of_each_pixel():
    """The compiled image equals its definition in numpy: the nearest return per pixel (repeated
    pixels, ties, empty pixels), eroded 3x3 with azimuth wrapping; points at the origin are skipped."""
    rng = np.random.default_rng(5)
    d = rng.normal(size=(20000, 3)) * (1.0, 1.0, 0.2)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = d * rng.uniform(0.5, 80.0, (20000, 1))
    pts[:50] = pts[50:100]  # ties
    pts[100:110] = 0.0
    pts[200:300, 1] = -1e-9  # azimuths just below 2 pi: the last column, wrapping onto the first
    p = dataclasses.replace(VisibilityParams(), ground_test=False)
    image = RangeImage.from_points(pts, p)
    ref, el0 = _reference_image(pts, p)
    assert image.el0 == pytest.approx(el0, abs=1e-12)
    assert np.isinf(ref).sum() > 100 and np.isfinite(ref).sum() > 1000
    np.testing.assert_array_equal(image.ranges, ref)
    empty = RangeImage.from_points(np.zeros((3, 3)), p)
    assert empty.ranges.shape == (1, 720) and np.isinf(empty.ranges).all()


def test_seen_through_equals_its_numpy_definition():
    """The compiled test against the numpy reference, range and ground tests, on a scan with bare
    ground (the ground bins say something) and points all around it, near and beyond the ranges."""
    rng = np.random.default_rng(8)
    ground = np.column_stack([rng.uniform(-30, 30, (30000, 2)), rng.normal(-1.7, 0.02, 30000)])
    wall = np.column_stack([np.full(3000, 12.0), rng.uniform(-20, 20, 3000), rng.uniform(-1.7, 3, 3000)])
    p = VisibilityParams()
    image = RangeImage.from_points(np.concatenate([ground, wall]), p)
    assert image.ground is not None and np.isfinite(image.ground).sum() > 100
    d = rng.normal(size=(20000, 3)) * (1.0, 1.0, 0.1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    local = d * rng.uniform(0.0, 45.0, (20000, 1))
    local[:2000, 2] = rng.uniform(-1.6, -1.0, 2000)  # low, over the bare ground
    ref = _reference_seen_through(image, local, p)
    assert 500 < ref.sum() < len(ref) - 500
    np.testing.assert_array_equal(image.seen_through(local, p), ref)


@pytest.mark.parametrize("use_imu", [True, False], ids=["imu", "lidar-only"])
def test_the_registration_filter_runs_only_after_an_imu_prediction(dyn_dir, use_imu):
    """``odometry_filter`` places the new scan at the predicted pose: after an IMU prediction it
    drops moving points from the registration; after a constant-velocity guess it stays off
    (that guess is off by decimetres in a turn and flagged static points: LiDAR-only on the
    motion-distorted 100 m world went from 0.13 to 8.3 m ATE), while the delayed insertion, at
    the registered pose, still keeps moving points out of the local map."""
    from flockmap.datasets.registry import open_dataset
    from flockmap.evaluation.metrics import evaluate
    from flockmap.pipeline import run_dataset

    cfg = load_config(overrides={"backend": {"enabled": False}, "ekf": {"use_imu": use_imu},
                                 "odometry": {"num_threads": 1}})
    res = run_dataset(open_dataset(dyn_dir, cfg.dataset), cfg, progress=False)
    st = res.stats
    assert st.moving_points_unmapped > 100, st
    if use_imu:
        assert st.moving_points_dropped > 100, st
    else:
        assert st.moving_points_dropped == 0, st
    ate = evaluate(res.gt, res.trajectory).ate.rmse
    assert ate < 0.01, ate  # measured 2.3 mm (IMU), 3.3 mm (LiDAR-only) over 40 scans


def test_experiment_dynamic_end_to_end_with_the_oracle(tmp_path, capsys):
    """`flockmap experiment dynamic --oracle` on the first 100 scans (the first corner): one row per
    system and fraction, the oracle only where there are movers, the ATE split into parts whose
    squares add up, and the oracle (the labelled movers deleted) no worse than flockmap on the
    same scans."""
    out = tmp_path / "dyn"
    assert main(["-q", "experiment", "dynamic", "--fractions", "0,0.3", "--frames", "100", "--oracle",
                 "--out", str(out)]) == 0
    assert "flockmap-oracle" in capsys.readouterr().out
    s = json.loads((out / "dynamic.json").read_text())
    assert (out / "dynamic.png").stat().st_size > 0 and (out / "config.yaml").exists()
    rows = {(r["system"], r["fraction_target"]): r for r in s["rows"]}
    assert set(rows) == {("flockmap", 0.0), ("kiss-icp", 0.0), ("flockmap", 0.3), ("kiss-icp", 0.3),
                         ("flockmap-oracle", 0.3)}
    for r in s["rows"]:
        assert r["ate_horizontal_rmse_m"] ** 2 + r["ate_vertical_rmse_m"] ** 2 == pytest.approx(r["ate_rmse_m"] ** 2)
    static, moving, oracle = rows["flockmap", 0.0], rows["flockmap", 0.3], rows["flockmap-oracle", 0.3]
    assert static["ate_rmse_m"] < 0.01 and moving["ate_rmse_m"] < 0.05
    assert oracle["ate_rmse_m"] <= moving["ate_rmse_m"]
    assert oracle["ate_growth"] == pytest.approx(oracle["ate_rmse_m"] / static["ate_rmse_m"])
    assert oracle.get("ghost_fraction") is None and moving["ghost_fraction"] is not None
