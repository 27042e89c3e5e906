"""Scan Context (mapping/scan_context.py) on synthetic clouds and on the simulator's closed tour.

The tour of the default 50 m world (seed 0, ~550 scans at 10 Hz) starts and ends at the same
spot, driving the same way, so its last ~20 scans revisit its first ones; nothing else on the
tour passes within 3 m of an earlier stretch. Scans are simulated on demand (~6 ms each) and
cached for the module; the whole file runs in a few seconds.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from flockmap.config import load_config
from flockmap.simulator import build_scenario
from flockmap.mapping.scan_context import (
    ScanContextDatabase,
    ScanContextError,
    distance,
    ring_key,
    scan_context,
    sector_key,
    yaw_from_shift,
)
from flockmap.geometry import se3
from flockmap.errors import FlockmapError

SECTOR_RAD = 2.0 * np.pi / 60
DB_STRIDE = 5  # the database holds every 5th scan
EXCLUDE_RECENT = 100  # scans: 10 s of driving


def _yaw(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


class Tour:
    def __init__(self) -> None:
        self.scen = build_scenario(load_config().simulator)
        self.n = self.scen.total_frames
        self.poses = self.scen.T_world_lidar(self.scen.scan_times())
        self.xyz = self.poses[:, :3, 3]
        self._points: dict[int, np.ndarray] = {}
        self._desc: dict[int, np.ndarray] = {}

    def points(self, k: int) -> np.ndarray:
        if k not in self._points:
            self._points[k] = self.scen.scan(k).points
        return self._points[k]

    def desc(self, k: int) -> np.ndarray:
        if k not in self._desc:
            self._desc[k] = scan_context(self.points(k))
        return self._desc[k]

    def database(self) -> ScanContextDatabase:
        db = ScanContextDatabase()
        for k in range(0, self.n, DB_STRIDE):
            db.add(k, self.desc(k))
        return db

    def gap(self, a: int, b: int) -> float:
        return float(np.linalg.norm(self.xyz[a] - self.xyz[b]))


@pytest.fixture(scope="module")
def tour() -> Tour:
    t = Tour()
    assert t.n > 500 and t.gap(0, t.n - 1) < 0.1  # a closed tour
    return t


@pytest.fixture(scope="module")
def db(tour) -> ScanContextDatabase:
    return tour.database()


# ------------------------------------------------------------------------------------------
# (1) the same place revisited
# ------------------------------------------------------------------------------------------


def test_revisit_is_the_top_match(tour, db):
    # the first scan near the end of the tour that is within 1 m of a start scan of the database
    q = next(k for k in range(tour.n // 2, tour.n) if tour.gap(k, 0) <= 1.0)
    assert tour.n - q > 10  # a real revisit, not the final standstill
    res = db.query(tour.desc(q), exclude_recent=EXCLUDE_RECENT, max_distance=1.0)
    assert res, "no candidate"
    key, dist, yaw = res[0]
    assert key <= max(db.keys) - EXCLUDE_RECENT  # recent entries are excluded
    assert tour.gap(key, q) < 2.0, f"top match {key} is {tour.gap(key, q):.1f} m away"
    far = [distance(tour.desc(q), tour.desc(k))[0] for k in db.keys if tour.gap(k, q) > 15.0]
    assert dist < 0.5 * float(np.median(far)), (dist, np.median(far))
    # the yaw of T_candidate_query agrees with the ground truth (same heading here)
    yaw_gt = _yaw(se3.relative(tour.poses[key], tour.poses[q]))
    assert abs(_wrap(yaw - yaw_gt)) <= SECTOR_RAD


# ------------------------------------------------------------------------------------------
# (2) yaw recovery and its sign
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw_deg", [37.0, -37.0, 150.0])
def test_yaw_from_rotated_scan(tour, yaw_deg):
    """Points of frame b rotated into frame a by T_a_b = from_yaw(yaw): distance(a, b)'s shift
    gives yaw_from_shift = yaw(T_a_b), within one sector, with its sign."""
    yaw = np.radians(yaw_deg)
    T_a_b = se3.from_yaw(yaw)
    pts_b = tour.points(300)
    pts_a = se3.transform_points(T_a_b, pts_b)
    da, db_ = scan_context(pts_a), scan_context(pts_b)
    dist, shift = distance(da, db_)
    est = yaw_from_shift(shift, 60)
    assert abs(_wrap(est - yaw)) <= SECTOR_RAD, (np.degrees(est), yaw_deg)
    assert np.sign(est) == np.sign(yaw)
    assert dist < 0.1
    # the reverse order gives the inverse yaw
    _, back = distance(db_, da)
    assert abs(_wrap(yaw_from_shift(back, 60) + yaw)) <= SECTOR_RAD
    # the coarse-to-fine search finds the same shift
    assert distance(da, db_, search_window=3)[1] == shift


def test_database_yaw_is_that_of_T_candidate_query(tour, db):
    """A revisit scan turned by 37 deg: the query's yaw is yaw(T_candidate_query) (ground truth)."""
    q = next(k for k in range(tour.n // 2, tour.n) if tour.gap(k, 0) <= 0.5)
    T_q_qr = se3.from_yaw(np.radians(-37.0))  # the turned sensor frame qr, seen from q
    pts_qr = se3.transform_points(se3.inv(T_q_qr), tour.points(q))  # p_qr = T_qr_q p_q
    res = db.query(scan_context(pts_qr), exclude_recent=EXCLUDE_RECENT, max_distance=1.0)
    key, _, yaw = res[0]
    assert tour.gap(key, q) < 2.0
    T_cand_qr = se3.relative(tour.poses[key], tour.poses[q]) @ T_q_qr
    yaw_gt = _yaw(T_cand_qr)
    assert abs(np.degrees(yaw_gt) + 37.0) < 3.0  # the revisit itself is nearly straight
    assert abs(_wrap(yaw - yaw_gt)) <= SECTOR_RAD, (np.degrees(yaw), np.degrees(yaw_gt))
    # with the coarse sector-key search as well
    key2, _, yaw2 = db.query(scan_context(pts_qr), exclude_recent=EXCLUDE_RECENT, max_distance=1.0,
                             search_window=3)[0]
    assert abs(_wrap(yaw2 - yaw_gt)) <= SECTOR_RAD


def test_yaw_from_shift_convention():
    assert yaw_from_shift(0, 60) == 0.0
    assert yaw_from_shift(6, 60) == pytest.approx(np.radians(36.0))
    assert yaw_from_shift(-6, 60) == pytest.approx(np.radians(-36.0))
    assert yaw_from_shift(54, 60) == pytest.approx(np.radians(-36.0))  # wrapped to [-pi, pi)
    assert yaw_from_shift(30, 60) == pytest.approx(-np.pi)


# ------------------------------------------------------------------------------------------
# (3) descriptor shape, bins, invariances, edge cases, errors
# ------------------------------------------------------------------------------------------


def test_shape_dtype_and_empty_cloud():
    d = scan_context(np.zeros((0, 3)))
    assert d.shape == (20, 60) and d.dtype == np.float32 and not d.any()
    assert scan_context(np.zeros((0, 3)), num_rings=8, num_sectors=12).shape == (8, 12)
    assert not scan_context(np.zeros(0)).any()
    assert distance(d, d) == (1.0, 0)  # nothing to compare: the largest distance, no crash
    assert not ring_key(d).any() and not sector_key(d).any()
    db = ScanContextDatabase()
    assert db.query(d, exclude_recent=0) == []
    db.add(0, d)
    assert db.query(d, exclude_recent=0, max_distance=1.0) == [(0, 1.0, 0.0)]
    assert db.query(d, exclude_recent=0) == []  # 1.0 > max_distance


def test_bins_hold_the_max_height_above_ground():
    h = 1.8
    pts = np.array([
        [2.0, 0.1, 0.5 - h],    # ring 0 (0-4 m), sector 0: height 0.5
        [3.0, 0.2, 2.5 - h],    # same bin, higher: 2.5 wins
        [1.0, 0.05, -0.3 - h],  # same bin, below the ground: clipped, 2.5 stays
        [-10.0, 0.0, 4.0 - h],  # 10 m at 180 deg: ring 2, sector 30
        [5.0, -0.01, 1.0 - h],  # just below +x (azimuth ~359.9 deg): ring 1, sector 59
        [0.0, 50.0, 7.0 - h],   # 50 m at 90 deg: ring 12, sector 15
        [0.0, -81.0, 9.0 - h],  # beyond max_radius: dropped
    ])
    d = scan_context(pts, lidar_height=h)
    expected = np.zeros((20, 60), np.float32)
    expected[0, 0], expected[2, 30], expected[1, 59], expected[12, 15] = 2.5, 4.0, 1.0, 7.0
    np.testing.assert_allclose(d, expected, atol=1e-6)
    np.testing.assert_allclose(ring_key(d)[[0, 1, 2, 12, 3]], [1 / 60, 1 / 60, 1 / 60, 1 / 60, 0])


def test_shift_rotation_and_scale_invariances(tour):
    d = tour.desc(200)
    for k in (0, 1, 7, 30, 59):
        dist, shift = distance(np.roll(d, k, axis=1), d)
        assert dist == pytest.approx(0.0, abs=1e-9) and shift == k
        np.testing.assert_array_equal(ring_key(np.roll(d, k, axis=1)), ring_key(d))
    other = tour.desc(330)
    d_ab, s_ab = distance(d, other)
    d_ba, s_ba = distance(other, d)
    assert d_ab == pytest.approx(d_ba, abs=1e-9) and (s_ab + s_ba) % 60 == 0
    assert 0.0 <= d_ab <= 1.0
    assert distance(d, 2.0 * d)[0] == pytest.approx(0.0, abs=1e-9)  # cosine: scale-free
    # rotating the cloud by whole sectors moves the columns and keeps the ring key
    turned = scan_context(se3.transform_points(se3.from_yaw(4 * SECTOR_RAD + 1e-3), tour.points(200)))
    dist, shift = distance(turned, d)
    assert shift == 4 and dist < 0.02
    np.testing.assert_allclose(ring_key(turned), ring_key(d), atol=0.05)


def test_errors():
    with pytest.raises(ScanContextError) as exc:
        scan_context(np.array([[1.0, np.nan, 0.0]]))
    assert isinstance(exc.value, FlockmapError)
    with pytest.raises(ValueError):
        scan_context(np.ones((5, 2)))
    with pytest.raises(ValueError):
        scan_context(np.ones((5, 3)), num_rings=0)
    with pytest.raises(ValueError):
        distance(np.zeros((20, 60)), np.zeros((20, 30)))
    db = ScanContextDatabase()
    db.add(3, np.ones((20, 60)))
    with pytest.raises(ScanContextError):
        db.add(3, np.ones((20, 60)))
    with pytest.raises(ValueError):
        db.add(4, np.ones((10, 60)))
    with pytest.raises(ValueError):
        db.query(np.ones((20, 60)), exclude_recent=-1)


def test_database_exclusion_by_key():
    rng = np.random.default_rng(0)
    def random_desc():  # rings of random occupancy, so that the ring keys differ
        occupied = rng.random((20, 60)) < rng.uniform(0.1, 0.9, (20, 1))
        return (rng.uniform(0.5, 5.0, (20, 60)) * occupied).astype(np.float32)

    descs = {k: random_desc() for k in range(0, 100, 10)}
    db = ScanContextDatabase()
    for k, d in descs.items():
        db.add(k, d)
    assert len(db) == 10 and 50 in db and 55 not in db
    found = lambda res: {r[0] for r in res}  # noqa: E731
    # exact self-match; exclude_recent counts in keys back from the newest key (90)
    assert db.query(descs[90], exclude_recent=0, top_k=1)[0][:2] == (90, pytest.approx(0.0, abs=1e-9))
    assert 90 not in found(db.query(descs[90], exclude_recent=1, top_k=10, max_distance=1.0))
    assert found(db.query(descs[90], exclude_recent=31, top_k=10, max_distance=1.0)) == {0, 10, 20, 30, 40, 50}
    # ... or back from query_key: later and recent keys are both left out
    assert found(db.query(descs[40], exclude_recent=20, query_key=45, max_distance=1.0)) == {0, 10, 20}
    assert db.query(descs[0], exclude_recent=200) == []
    # the yaw of T_candidate_query: the query is the candidate turned by +5 sectors
    # (query = roll(candidate, 5)), so T_query_candidate has yaw +30 deg
    key, dist, yaw = db.query(np.roll(descs[20], 5, axis=1), exclude_recent=0, top_k=10)[0]
    assert key == 20 and dist == pytest.approx(0.0, abs=1e-9)
    assert yaw == pytest.approx(-np.radians(30.0))


def test_descriptor_and_query_timing(tour, db):
    pts = tour.points(100)
    scan_context(pts)
    ts = []
    for _ in range(30):
        t0 = time.perf_counter()
        scan_context(pts)
        ts.append(time.perf_counter() - t0)
    ms = 1e3 * float(np.median(ts))
    d = tour.desc(100)
    t0 = time.perf_counter()
    for _ in range(30):
        db.query(d, exclude_recent=EXCLUDE_RECENT)
    q_ms = 1e3 * (time.perf_counter() - t0) / 30
    print(f"\nscan_context: {ms:.2f} ms for {len(pts)} points; query ({len(db)} entries): {q_ms:.2f} ms")
    assert ms < 10.0 and q_ms < 10.0  # ~0.8 ms and ~0.15 ms measured; loose for busy CI machines


# ------------------------------------------------------------------------------------------
# (4) retrieval over the last 20% of the tour
# ------------------------------------------------------------------------------------------


def test_retrieval_over_the_tour(tour, db):
    """Top-1 retrieval for every scan of the last 20% of the tour against every 5th scan.

    Measured (seed 0, defaults): 28 queries have a database entry within 3 m; the top result is
    within 5 m of the truth for 20 of them (0.71), and for all 19 within 1 m. The misses are
    1.5-3.2 m from the start and match perimeter streets elsewhere that look alike (same wall
    on the right). Of the top results with dist <= 0.1, 18 of 20 are right.
    """
    keys = np.array(db.keys)
    rows = []  # (offset to the nearest allowed entry, top result correct, top dist)
    for q in range(int(0.8 * tour.n), tour.n):
        allowed = keys[keys <= q - EXCLUDE_RECENT]
        offset = float(np.linalg.norm(tour.xyz[allowed] - tour.xyz[q], axis=1).min())
        res = db.query(tour.desc(q), exclude_recent=EXCLUDE_RECENT, query_key=q, max_distance=1.0)
        key, dist, _ = res[0]
        assert key <= q - EXCLUDE_RECENT
        rows.append((offset, tour.gap(key, q) < 5.0, dist))
    offset, correct, dist = (np.array(c) for c in zip(*rows))
    pos = offset <= 3.0
    frac = correct[pos].mean()
    frac_1m = correct[offset <= 1.0].mean()
    accepted = dist <= 0.1
    precision = (correct & pos & accepted).sum() / max(accepted.sum(), 1)
    print(f"\nretrieval: {correct[pos].sum()}/{pos.sum()} = {frac:.2f} of revisits within 3 m, "
          f"{correct[offset <= 1.0].sum()}/{(offset <= 1.0).sum()} within 1 m; "
          f"precision at dist <= 0.1: {(correct & pos & accepted).sum()}/{accepted.sum()}")
    assert pos.sum() >= 20
    assert frac >= 0.6
    assert frac_1m >= 0.9
    assert precision >= 0.8
