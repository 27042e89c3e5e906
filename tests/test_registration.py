"""Registration backends and ``flockmap register``: known-transform recovery, seeded.

Clouds: a generated asymmetric shape (an L-shaped bracket with unequal legs and a cylindrical
boss off its centre line: no rotational symmetry), always; and the Stanford bunny when the shared
data holds it. Sources are a random 80% subset of the model, moved by a random rigid transform
(any rotation up to 180 deg, translation up to a diagonal per axis) and jittered with Gaussian
noise of 0.2% of the diagonal; the target is the whole model.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from flockmap.cli import main
from flockmap.experiments.register import OUTPUT_FILES
from flockmap.geometry import se3
from flockmap.io.clouds import read_points, write_points_ply
from flockmap.registration.errors import RegistrationError
from flockmap.registration.registrars import RegistrationParams, diagonal, register
from flockmap.registration.rigid_objective import DistanceField
from conftest import require

BUNNY = Path("registration_pairs/stanford_bunny/bun_zipper_res3.ply")
MAX_ROT_DEG = 2.0
MAX_TRANS_FRACTION = 0.01  # of the target's diagonal


# ---------------------------------------------------------------------------- shapes


def _box_surface(rng: np.random.Generator, lo, hi, n: int) -> np.ndarray:
    """``n`` points uniform on the surface of an axis-aligned box."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    s = hi - lo
    areas = np.array([s[1] * s[2], s[0] * s[2], s[0] * s[1]] * 2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    pts = rng.uniform(lo, hi, size=(n, 3))
    axis = face % 3
    pts[np.arange(n), axis] = np.where(face < 3, lo[axis], hi[axis])
    return pts


def _cylinder_surface(rng: np.random.Generator, base, radius: float, height: float, n: int) -> np.ndarray:
    """``n`` points uniform on a closed z-aligned cylinder standing on ``base``."""
    side, caps = 2 * np.pi * radius * height, 2 * np.pi * radius**2
    on_side = rng.random(n) < side / (side + caps)
    phi = rng.uniform(0, 2 * np.pi, n)
    r = np.where(on_side, radius, radius * np.sqrt(rng.random(n)))
    z = np.where(on_side, rng.uniform(0, height, n), np.where(rng.random(n) < 0.5, 0.0, height))
    return np.asarray(base) + np.c_[r * np.cos(phi), r * np.sin(phi), z]


def bracket(n: int = 2000, seed: int = 0) -> np.ndarray:
    """An L-bracket (0.30 m base, 0.18 m upright, 0.12 m wide) with a boss off its centre line."""
    rng = np.random.default_rng(seed)
    base = _box_surface(rng, [0.0, 0.0, 0.0], [0.30, 0.12, 0.02], int(0.42 * n))
    upright = _box_surface(rng, [0.0, 0.0, 0.02], [0.02, 0.12, 0.18], int(0.30 * n))
    boss = _cylinder_surface(rng, [0.21, 0.035, 0.02], 0.025, 0.07, n - len(base) - len(upright))
    return np.vstack([base, upright, boss]) - [0.1, 0.05, 0.05]


@pytest.fixture(scope="module")
def bracket_model() -> np.ndarray:
    return bracket(3000)


@pytest.fixture(scope="module")
def bunny_model(shared_data) -> np.ndarray:
    return read_points(require(shared_data / BUNNY))[0]


@pytest.fixture(params=["bracket", "bunny"])
def model(request) -> np.ndarray:
    return request.getfixturevalue(f"{request.param}_model")


def make_pair(model: np.ndarray, seed: int, max_angle: float = np.pi):
    """(source, T_target_source): the source is a noisy 80% subset of ``model`` moved by inv(T)."""
    rng = np.random.default_rng(1000 + seed)
    diag = diagonal(model)
    T = se3.random_T(rng, max_angle, diag)
    idx = rng.choice(len(model), int(0.8 * len(model)), replace=False)
    source = se3.transform_points(se3.inv(T), model[idx]) + rng.normal(0.0, 0.002 * diag, (len(idx), 3))
    return source, T


def assert_recovered(T_true, T_est, diag, result=None):
    trans, rot_deg = se3.pose_error(T_true, T_est)
    assert rot_deg < MAX_ROT_DEG and trans < MAX_TRANS_FRACTION * diag, \
        f"rotation error {rot_deg:.2f} deg, translation error {100 * trans / diag:.2f}% of the diagonal"
    if result is not None:
        assert result.converged and result.reason == "" and result.fitness > 0.8


# ---------------------------------------------------------------------------- recovery


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_pso_icp_recovers_any_rotation(model, seed):
    source, T = make_pair(model, seed)
    res = register("pso-icp", source, model, seed=seed)
    assert_recovered(T, res.T_target_source, diagonal(model), res)
    assert res.iterations > 0 and len(res.history) == res.iterations + 1
    assert se3.is_rigid(res.T_target_source)


@pytest.mark.parametrize("method", ["ransac", "fgr"])
@pytest.mark.parametrize("seed", [0, 1])
def test_feature_methods_recover_any_rotation(model, method, seed):
    """``register`` does not seed Open3D's global RNG (RANSAC and FGR draw from it), so the test does."""
    import open3d as o3d

    source, T = make_pair(model, seed)
    o3d.utility.random.seed(seed)
    res = register(method, source, model, seed=seed)
    assert_recovered(T, res.T_target_source, diagonal(model), res)


def test_pso_alone_lands_near_the_answer(bracket_model):
    """Without ICP the swarm is coarse, but within a few degrees and percent."""
    source, T = make_pair(bracket_model, 0)
    res = register("pso", source, bracket_model, seed=0)
    trans, rot_deg = se3.pose_error(T, res.T_target_source)
    assert rot_deg < 5.0 and trans < 0.03 * diagonal(bracket_model) and res.converged


def test_pso_icp_is_reproducible(bracket_model):
    source, _ = make_pair(bracket_model, 7)
    a = register("pso-icp", source, bracket_model, seed=3)
    b = register("pso-icp", source, bracket_model, seed=3)
    assert a.history == b.history  # the swarm is bit-identical
    # Open3D's multi-threaded ICP reductions may differ in the last bits from run to run
    np.testing.assert_allclose(a.T_target_source, b.T_target_source, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_icp_from_a_10_degree_perturbation(model, seed):
    source, T = make_pair(model, 10 + seed)
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    c = source.mean(axis=0)
    R = se3.so3_exp(np.radians(10.0) * axis)  # 10 deg about the source centroid, plus a 1% nudge
    P = se3.make_T(R, c - R @ c + 0.01 * diagonal(model) * axis)
    res = register("icp", source, model, T_init=T @ P)
    assert se3.pose_error(T, T @ P)[1] == pytest.approx(10.0)
    assert_recovered(T, res.T_target_source, diagonal(model), res)


# ---------------------------------------------------------------------------- building blocks


def test_distance_field_against_a_kdtree():
    rng = np.random.default_rng(0)
    target = bracket(1500, seed=1)
    voxel, trunc = 0.01, 0.05
    field = DistanceField(target, voxel, trunc)
    lo, hi = target.min(axis=0) - 0.2, target.max(axis=0) + 0.2  # reaches past the grid on every side
    queries = np.vstack([rng.uniform(lo, hi, size=(20000, 3)), target + rng.normal(0, 0.005, target.shape)])
    oracle = np.minimum(cKDTree(target).query(queries)[0], trunc)
    got = field(queries)
    assert got.shape == (len(queries),)
    assert np.all(got <= trunc + 1e-6) and np.all(got >= 0)
    assert np.max(np.abs(got - oracle)) <= np.sqrt(3) * voxel + 1e-6  # within one voxel diagonal
    far = field(np.array([[100.0, -100.0, 50.0], [-1e6, 0.0, 0.0]]))  # off the grid: truncation
    assert np.allclose(far, trunc)
    assert field(queries.reshape(-1, 2, 3)).shape == (len(queries) // 2, 2)  # any leading shape


def test_so3_exp_batch_matches_so3_exp():
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.r_[0.0, 1e-14, 1e-9, 1e-6, rng.uniform(0, np.pi, 30), np.pi - 1e-9, np.pi, 4.0, 7.5, 12.0, 20.0]
    rotvecs = axes * angles[:, None]
    got = se3.so3_exp_batch(rotvecs)
    assert got.shape == (40, 3, 3)
    for rv, R in zip(rotvecs, got):
        np.testing.assert_allclose(R, se3.so3_exp(rv), atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


# ---------------------------------------------------------------------------- failures


def test_disjoint_clouds_fail_explicitly(bracket_model):
    """ICP between clouds with no overlap: converged False with a reason, not an identity passed off."""
    diag = diagonal(bracket_model)
    far = bracket(800, seed=5) + [100 * diag, 0.0, 0.0]
    res = register("icp", far, bracket_model)
    assert not res.converged and res.reason and "fitness" in res.reason
    assert res.fitness < RegistrationParams().min_fitness


def test_pso_alone_reports_no_overlap_as_a_failure(bracket_model):
    noise = np.random.default_rng(0).uniform(-5.0, 5.0, size=(2000, 3))  # a 10 m cube of noise
    res = register("pso", noise, bracket_model, seed=0)
    assert res.fitness < RegistrationParams().min_fitness
    assert not res.converged


@pytest.mark.parametrize("method", ["icp", "pso-icp", "fgr"])
def test_unusable_clouds_raise(bracket_model, method):
    nan_cloud = bracket_model.copy()
    nan_cloud[17, 1] = np.nan
    with pytest.raises(RegistrationError, match="NaN"):
        register(method, nan_cloud, bracket_model)
    with pytest.raises(RegistrationError, match="at least 10 points"):
        register(method, bracket_model, bracket_model[:9])
    with pytest.raises(RegistrationError, match="Nx3"):
        register(method, bracket_model[:, :2], bracket_model)


def test_unknown_method_raises(bracket_model):
    with pytest.raises(RegistrationError, match="unknown registration method"):
        register("ndt", bracket_model, bracket_model)


# ---------------------------------------------------------------------------- CLI


def _write(path: Path, points: np.ndarray) -> Path:
    ext = path.suffix
    if ext == ".npy":
        np.save(path, points)
    elif ext == ".xyz":
        np.savetxt(path, points, fmt="%.9f")
    elif ext == ".ply":
        write_points_ply(path, points)
    elif ext == ".bin":
        np.c_[points, np.zeros(len(points))].astype("<f4").tofile(path)
    return path


@pytest.fixture(scope="module")
def tiny_pair():
    """A 600-point target and a 480-point source moved by a known, large transform."""
    target = bracket(600, seed=2)
    source, T = make_pair(target, 21)
    return source, target, T


@pytest.mark.parametrize("src_ext,tgt_ext", [(".npy", ".xyz"), (".ply", ".npy"), (".xyz", ".ply")])
def test_cli_register_end_to_end(tmp_path, capsys, tiny_pair, src_ext, tgt_ext):
    import matplotlib.image as mpimg

    source, target, T = tiny_pair
    src = _write(tmp_path / f"source{src_ext}", source)
    tgt = _write(tmp_path / f"target{tgt_ext}", target)
    out = tmp_path / "out"
    assert main(["register", str(src), str(tgt), "--seed", "1", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "pso-icp" in captured.out and "warning" not in captured.err
    for name in OUTPUT_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    # no temp file left behind, only the mark of a complete results folder
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == [".flockmap-results"]

    T_est = np.loadtxt(out / "T_target_source.txt")
    assert T_est.shape == (4, 4) and se3.is_rigid(T_est)
    assert_recovered(T, T_est, diagonal(target))

    report = json.loads((out / "result.json").read_text())
    assert set(report) == {"method", "fitness", "inlier_rmse", "time_s", "iterations", "converged", "reason", "seed",
                           "voxel_m", "voxel_auto", "source", "target", "T_target_source"}
    assert report["voxel_auto"] is True and 0 < report["voxel_m"] <= (1 + 1e-9) * diagonal(target) / 50
    assert report["method"] == "pso-icp" and report["seed"] == 1 and report["converged"] is True
    assert report["reason"] == "" and report["fitness"] > 0.8 and 0 < report["inlier_rmse"] < 0.01 * diagonal(target)
    assert 0 < report["time_s"] < 30 and report["iterations"] > 0
    assert report["source"] == str(src) and report["target"] == str(tgt)
    np.testing.assert_allclose(np.array(report["T_target_source"]), T_est, atol=1e-12)

    aligned, _ = read_points(out / "aligned.ply")
    np.testing.assert_allclose(aligned, se3.transform_points(T_est, source), atol=1e-9)
    for png in ("convergence.png", "before_after.png"):
        img = mpimg.imread(out / png)[..., :3]
        assert img.std() > 0.02, f"{png} is blank"
    red, green, blue = _panel_colours(out / "before_after.png")
    assert red[0] > 50 and red[1] == 0  # the source before: left panel only
    assert green[1] > 50 and green[0] == 0  # the aligned source: right panel only
    assert blue[0] > 50 and blue[1] > 50  # the target in both


def _panel_colours(png: Path):
    """(red, green, blue) pixel counts of the (left, right) panels of before_after.png."""
    import matplotlib.image as mpimg

    img = mpimg.imread(png)[..., :3]
    assert img.shape[1] > img.shape[0]  # two panels side by side
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    masks = [(r > 0.6) & (g < 0.3) & (b < 0.3), (g > 0.3) & (r < 0.3) & (b < 0.3), (b > 0.6) & (r < 0.3) & (g < 0.3)]
    half = img.shape[1] // 2
    return [(int(m[:, :half].sum()), int(m[:, half:].sum())) for m in masks]


def test_cli_icp_with_init_and_a_method_without_history(tmp_path, capsys, tiny_pair):
    source, target, T = tiny_pair
    src, tgt = _write(tmp_path / "s.npy", source), _write(tmp_path / "t.npy", target)
    c = source.mean(axis=0)
    R = se3.so3_exp(np.radians([4.0, -5.0, 3.0]))
    init = T @ se3.make_T(R, c - R @ c)
    np.savetxt(tmp_path / "init.txt", init)
    out = tmp_path / "icp"
    assert main(["register", str(src), str(tgt), "--method", "icp", "--init", str(tmp_path / "init.txt"),
                 "--out", str(out)]) == 0
    report = json.loads((out / "result.json").read_text())
    assert report["method"] == "icp" and report["converged"] and report["iterations"] == -1
    assert_recovered(T, np.loadtxt(out / "T_target_source.txt"), diagonal(target))
    assert (out / "convergence.png").is_file() and "warning" not in capsys.readouterr().err


def test_cli_failed_registration_writes_files_and_warns(tmp_path, capsys, tiny_pair):
    """Disjoint clouds with ICP: exit 0, every file written, converged false, one warning line."""
    _, target, _ = tiny_pair
    src = _write(tmp_path / "far.npy", bracket(500, seed=9) + [50.0, 0.0, 0.0])
    tgt = _write(tmp_path / "t.npy", target)
    out = tmp_path / "fail"
    assert main(["register", str(src), str(tgt), "--method", "icp", "--out", str(out)]) == 0
    for name in OUTPUT_FILES:
        assert (out / name).is_file(), name
    report = json.loads((out / "result.json").read_text())
    assert report["converged"] is False and report["reason"]
    red, green, blue = _panel_colours(out / "before_after.png")  # 50 m apart, both still in view
    assert red[0] > 0 and green[1] > 0 and min(blue) > 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flockmap: warning:") and "did not converge" in err[0]


def _bad_inputs(tmp: Path, good: np.ndarray):
    """(name, argv-maker) for each bad input; the maker writes the files and returns (argv, culprit)."""
    def cloud(name, pts):
        return _write(tmp / name, pts)

    def raw(name, data: bytes):
        (tmp / name).write_bytes(data)
        return tmp / name

    nan = good.copy()
    nan[3, 2] = np.nan
    return {
        "missing": lambda: (tmp / "nope.ply", None),
        "empty .npy": lambda: (cloud("empty.npy", np.zeros((0, 3))), None),
        "NaN points": lambda: (cloud("nan.npy", nan), None),
        "bad .bin size": lambda: (raw("cut.bin", np.zeros((40, 4), "<f4").tobytes()[:-6]), None),
        "too few points": lambda: (cloud("few.xyz", good[:5]), None),
        "all points coincide": lambda: (cloud("dot.npy", np.ones((50, 3))), None),
        "unknown extension": lambda: (raw("cloud.las", b"x" * 32), None),
        "init 3x3": lambda: (None, raw("init.txt", b"1 0 0\n0 1 0\n0 0 1\n")),
        "init not rigid": lambda: (None, raw("init.txt", b"2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")),
        "init NaN": lambda: (None, raw("init.txt", b"1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")),
        "init text": lambda: (None, raw("init.txt", b"identity\n")),
        "init missing": lambda: (None, tmp / "no_init.txt"),
    }


@pytest.mark.parametrize("case", list(_bad_inputs(Path("."), np.zeros((20, 3)))))
def test_cli_bad_inputs_give_one_error_line_naming_the_file(tmp_path, capsys, tiny_pair, case):
    source, target, _ = tiny_pair
    good_src, tgt = _write(tmp_path / "good.npy", source), _write(tmp_path / "t.npy", target)
    bad_cloud, bad_init = _bad_inputs(tmp_path, source)[case]()
    src = bad_cloud or good_src
    argv = ["register", str(src), str(tgt), "--out", str(tmp_path / "out")]
    if bad_init is not None:
        argv += ["--init", str(bad_init)]
    capsys.readouterr()
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    culprit = bad_cloud or bad_init
    assert len(err) == 1 and err[0].startswith("flockmap: error:") and str(culprit) in err[0], err
    assert not (tmp_path / "out").exists()  # nothing written


def test_cli_unknown_method_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["register", "a.npy", "b.npy", "--method", "ndt", "--out", str(tmp_path)])
    assert exc.value.code == 2


def test_cli_help_documents_the_exit_status(capsys):
    with pytest.raises(SystemExit):
        main(["register", "--help"])
    text = capsys.readouterr().out
    assert "converged" in text and "exit status" in text and "T_target_source.txt" in text


def test_a_degenerate_source_is_not_called_a_success(bunny_model):
    """200 collinear points fit the bunny perfectly (fitness 1.0) at many poses: the registration
    is rank-deficient (a turn about the line is free), so it must come back unconverged, saying so;
    well-spread clouds stay far from the threshold."""
    from flockmap.registration.information import DEGENERATE_CONDITION, conditioning, point_information

    c, ext = bunny_model.mean(axis=0), float(np.ptp(bunny_model, axis=0).max())
    line = c + np.outer(np.linspace(-0.3, 0.3, 200) * ext, [1.0, 0.3, 0.2])
    res = register("pso-icp", line, bunny_model, RegistrationParams(), seed=0)
    assert not res.converged and res.fitness > 0.9 and "degenerate" in res.reason, res  # measured fitness 1.0
    assert not register("icp", line, bunny_model, RegistrationParams(), seed=0).converged  # (off the surface too)
    assert conditioning(point_information(line), line) < 1e-12
    assert conditioning(point_information(line[:1]), line[:1]) < 1e-12  # one point: every turn is free
    # measured 0.44 on the bunny, 0.46 on a flat patch: 5 orders of magnitude above the threshold
    for cloud in (bunny_model, c + np.c_[np.random.default_rng(0).uniform(-0.02, 0.02, (500, 2)), np.zeros(500)]):
        assert conditioning(point_information(cloud), cloud) > 1e4 * DEGENERATE_CONDITION
    assert register("icp", bunny_model[::2], bunny_model, RegistrationParams(), seed=0).converged


# ---------------------------------------------------------------------------- sensor data: the fine voxel

FRAGMENT = Path("registration_pairs/open3d_feature_no_gt/cloud_bin_0.pcd")


def test_auto_voxel_follows_the_point_spacing_within_the_extent(shared_data, bunny_model):
    from flockmap.registration.registrars import AUTO_VOXEL_BOUNDS, auto_voxel

    frag = read_points(require(shared_data / FRAGMENT))[0]
    v = auto_voxel(frag, frag)
    assert 0.025 < v < 0.035, v  # measured 3.1 cm: the fragment's own spacing, not 1/50 of its 3.1 m diagonal
    assert v < diagonal(frag) / 50
    assert 0.003 < auto_voxel(bunny_model, bunny_model) <= diagonal(bunny_model) / 50  # measured 4.3 mm
    # a dense clump near the sensor does not ask for a millimetre voxel over 20 m
    rng = np.random.default_rng(0)
    scan = np.r_[rng.normal(0.0, 0.002, (5000, 3)), rng.uniform(-10.0, 10.0, (500, 3))]
    assert auto_voxel(scan, scan) == pytest.approx(AUTO_VOXEL_BOUNDS[0] * diagonal(scan))


def test_the_fine_voxel_refines_coarse_to_fine(bracket_model):
    """ICP from a 3 deg start at 1/50 of the diagonal, then down to 1/200: the answer gets closer."""
    source, T = make_pair(bracket_model, 4)
    start = T @ se3.make_T(se3.so3_exp(np.radians([2.0, -2.0, 1.0])), [0.004, 0.0, -0.003])
    diag = diagonal(bracket_model)
    coarse = register("icp", source, bracket_model, RegistrationParams(), T_init=start)
    fine = register("icp", source, bracket_model, RegistrationParams(voxel=diag / 200), T_init=start)
    assert fine.converged and se3.pose_error(T, fine.T_target_source)[0] < se3.pose_error(T, coarse.T_target_source)[0]
    with pytest.raises(RegistrationError, match="voxel"):
        register("icp", source, bracket_model, RegistrationParams(voxel=float("nan")))


@pytest.mark.parametrize("value", ["0", "-0.05", "nan", "inf", "abc"])
def test_cli_voxel_must_be_a_finite_positive_length(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exc:
        main(["register", "a.npy", "b.npy", "--voxel", value, "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(err) == 1 and "--voxel" in err[0], err
    assert not (tmp_path / "out").exists()


def test_cli_register_records_the_voxel(tmp_path, capsys, tiny_pair):
    source, target, T = tiny_pair
    src, tgt = _write(tmp_path / "s.npy", source), _write(tmp_path / "t.npy", target)
    assert main(["register", str(src), str(tgt), "--method", "ransac", "--voxel", "0.004",
                 "--out", str(tmp_path / "a")]) == 0
    res = json.loads((tmp_path / "a" / "result.json").read_text())
    assert res["voxel_m"] == 0.004 and res["voxel_auto"] is False and res["converged"]
    assert "voxel 0.004 m" in capsys.readouterr().out


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_pso_icp_recovers_a_real_partial_overlap_fragment_pair(shared_data, seed):
    """A real indoor fragment (every second point of Redwood's cloud_bin_0) cut into two parts that
    share 57% of each, the source turned by 120 deg about a random axis and shifted (the indoor
    benchmark's pair and trial): pso-icp with the automatic voxel lands within 5 deg and 10 cm of
    the exact ground truth (measured 0.10-0.27 deg, 0.4-1.3 cm for seeds 0-3; without the voted
    translations and the narrow ICP seed 3 ended 23 deg, 62 cm off)."""
    from flockmap.bench.indoor_registration import IndoorPair, crop_pair, make_trial
    from flockmap.registration.registrars import sensor_params

    frag = read_points(require(shared_data / FRAGMENT))[0][::2]
    rng = np.random.default_rng(seed)
    src, tgt = crop_pair(frag, rng)
    source, T = make_trial(IndoorPair("crop", src, tgt, np.eye(4), ""), 120.0, rng)
    params = sensor_params(source, tgt)
    assert 0.03 < params.voxel < 0.06  # the halved fragment's spacing
    res = register("pso-icp", source, tgt, params, seed=0)
    trans, rot_deg = se3.pose_error(T, res.T_target_source)
    assert res.converged and rot_deg < 5.0 and trans < 0.10, (rot_deg, trans)


def test_translation_vote_finds_the_translation_among_wrong_matches():
    """Under the right rotation the right matches vote for one translation; 80% wrong matches
    scatter. The vote recovers it (to the right matches' noise), the centroids do not."""
    from flockmap.registration.registrars import vote_translations

    rng = np.random.default_rng(0)
    p = rng.uniform(-1.0, 1.0, size=(400, 3))
    R = se3.so3_exp(np.array([0.3, -1.2, 0.8]))
    t = np.array([0.7, -0.4, 1.1])
    q = p @ R.T + t + rng.normal(0.0, 0.005, p.shape)
    wrong = rng.random(len(p)) < 0.8
    q[wrong] = rng.uniform(-2.0, 2.0, size=(wrong.sum(), 3))
    R_other = se3.so3_exp(np.array([2.0, 0.1, -0.5]))
    votes = vote_translations(np.stack([R, R_other]), p, q, 0.05)
    assert np.linalg.norm(votes[0] - t) < 0.01
    assert np.linalg.norm((q.mean(axis=0) - R @ p.mean(axis=0)) - t) > 0.2  # the centroid guess is off
