"""``flockmap bench registration --indoor``: global registration of real indoor RGB-D fragments.

The data: the two Redwood fragments Open3D ships (``registration_pairs/open3d_feature_no_gt``,
about 3,500-3,900 points each at about 3 cm spacing, no ground truth). Two kinds of pairs:

* ``crop``, exact ground truth: one real fragment cut by a random plane (seeded) into two parts
  that share 40% of its points (the source 0-70% along the plane's normal, the target 30-100%:
  57% of each part overlaps the other),
  each part a random 85% of its points (so the two do not hold the very same points) and the
  source jittered by 4 mm Gaussian noise; the source is then moved by a known transform.
* ``real``, a reference: the two fragments as recorded, ``cloud_bin_0`` onto ``cloud_bin_1``.
  Their reference transform is established here once by a careful multi-start fine
  registration (RANSAC-FPFH from 8 seeds, each refined coarse-to-fine down to the point
  spacing; the best fitness wins, and the spread of the 8 answers is reported): a reference,
  not ground truth.

Each trial turns the source about a random (seeded) axis through its centroid by 60, 90, 120, 150
or 170 degrees and shifts it by up to 0.5 m per axis. Success: within 5 degrees and 10 cm of the
ground truth (or reference). Every method runs on the same trials, in two settings: ``before``,
the global stage's voxel alone (1/50 of the diagonal, how ``register`` worked before the
coarse-to-fine refinement), and ``after``, ``sensor_params``: the automatic fine voxel (the point
spacing) with the coarse-to-fine refinement, pso-icp's swarm scoring the best-fitting half of
its points, starting each screened rotation at the translation its FPFH matches vote for, and
its candidates refined by narrow and wide ICP and ranked at the fine scale (what ``flockmap
register`` now does). Times include each method's preprocessing.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flockmap.errors import DatasetError
from flockmap.geometry import se3
from flockmap.io.clouds import read_points
from flockmap.registration.registrars import RegistrationParams, auto_voxel, register, sensor_params

ANGLES_DEG = (60, 90, 120, 150, 170)
METHODS = ("pso-icp", "ransac", "fgr")
SETTINGS = ("before", "after")
MAX_ROT_DEG = 5.0
MAX_TRANS_M = 0.10
CROP = (0.30, 0.70)  # the source keeps [0, 0.70], the target [0.30, 1] of the points along the cut's normal
KEEP = 0.85  # each part keeps this random fraction of its points
NOISE_M = 0.004  # Gaussian noise on the source
SHIFT_M = 0.5  # |translation| per axis, on top of the turn about the centroid
FRAGMENTS = Path("registration_pairs/open3d_feature_no_gt")


@dataclass
class IndoorPair:
    name: str
    source: np.ndarray
    target: np.ndarray
    T_ref: np.ndarray  # T_target_source of the unturned pair
    note: str


def crop_pair(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(source, target): two overlapping parts of one real fragment, in its own frame."""
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    along = points @ normal
    lo, hi = np.quantile(along, CROP)
    source, target = points[along <= hi], points[along >= lo]
    source = source[rng.random(len(source)) < KEEP]
    target = target[rng.random(len(target)) < KEEP]
    return source + rng.normal(0.0, NOISE_M, source.shape), target


def real_reference(source: np.ndarray, target: np.ndarray, starts: int = 8) -> tuple[np.ndarray, str]:
    """The real pair's reference T_target_source and a note on how well the starts agree."""
    fine = RegistrationParams(voxel=auto_voxel(source, target), icp_iterations=100)
    results = [register("ransac", source, target, fine, seed=s) for s in range(starts)]
    best = max(results, key=lambda r: (r.fitness, -r.inlier_rmse))
    spread = [se3.pose_error(best.T_target_source, r.T_target_source) for r in results]
    agree = sum(t < 0.01 and d < 0.5 for t, d in spread)
    note = (f"reference, not ground truth: best of {starts} RANSAC-FPFH starts refined to {fine.voxel * 100:.1f} cm "
            f"(fitness {best.fitness:.3f}, RMSE {best.inlier_rmse * 100:.2f} cm; {agree}/{starts} starts within "
            "1 cm and 0.5 deg of it)")
    return best.T_target_source, note


def load_indoor_pairs(data_root: Path, seed: int = 0) -> list[IndoorPair]:
    folder = data_root / FRAGMENTS
    paths = [folder / "cloud_bin_0.pcd", folder / "cloud_bin_1.pcd"]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise DatasetError(f"{missing[0]}: not found (the indoor benchmark needs the Redwood fragments)")
    frag0, frag1 = (read_points(p)[0] for p in paths)
    pairs = []
    for k, frag in enumerate((frag0, frag1)):
        rng = np.random.default_rng([seed, k, 11])
        src, tgt = crop_pair(frag, rng)
        pairs.append(IndoorPair(f"crop-bin{k}", src, tgt, np.eye(4),
                                f"exact ground truth: cloud_bin_{k} cut into two parts sharing "
                                f"{100 * (CROP[1] - CROP[0]):.0f}% of its points"))
    T_ref, note = real_reference(frag0, frag1)
    pairs.append(IndoorPair("real-bin0-bin1", frag0, frag1, T_ref, note))
    return pairs


def make_trial(pair: IndoorPair, angle_deg: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(source points, T_target_source ground truth): the source turned about its centroid and shifted."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = se3.so3_exp(axis * np.radians(angle_deg))
    c = pair.source.mean(axis=0)
    P = se3.make_T(R, c - R @ c + rng.uniform(-SHIFT_M, SHIFT_M, 3))
    return se3.transform_points(P, pair.source), pair.T_ref @ se3.inv(P)


def settings_params(setting: str, source: np.ndarray, target: np.ndarray) -> RegistrationParams:
    return RegistrationParams() if setting == "before" else sensor_params(source, target)


def run_indoor_bench(data_root: Path, trials: int = 8, seed: int = 0, methods=METHODS, settings=SETTINGS,
                     angles=ANGLES_DEG, progress: bool = True) -> dict:
    pairs = load_indoor_pairs(data_root, seed)
    total = len(pairs) * len(angles) * trials * len(methods) * len(settings)
    bar = tqdm(total=total, desc="indoor", unit="reg", disable=not progress, leave=False)
    records = []
    for pair in pairs:
        for angle in angles:
            rng = np.random.default_rng([seed, zlib.crc32(pair.name.encode()), int(angle)])
            for k in range(trials):
                src, T_gt = make_trial(pair, angle, rng)
                for setting in settings:
                    params = settings_params(setting, src, pair.target)
                    for m in methods:
                        t0 = time.perf_counter()
                        res = register(m, src, pair.target, params, seed=k)
                        dt = time.perf_counter() - t0
                        te, re = se3.pose_error(T_gt, res.T_target_source)
                        records.append({"pair": pair.name, "angle_deg": angle, "trial": k, "setting": setting,
                                        "method": m, "ok": bool(te < MAX_TRANS_M and re < MAX_ROT_DEG),
                                        "rot_err_deg": re, "trans_err_m": te, "fitness": res.fitness,
                                        "time_s": dt})
                        bar.update()
    bar.close()
    return {"records": records, "notes": {p.name: p.note for p in pairs}, "trials": trials,
            "success": f"rotation error < {MAX_ROT_DEG:g} deg and translation error < {100 * MAX_TRANS_M:g} cm"}


def summary_rows(bench: dict) -> list[dict]:
    """One row per (setting, method): success per angle and over all, median time, median errors of successes."""
    rows = []
    recs = bench["records"]
    for setting in dict.fromkeys(r["setting"] for r in recs):
        for m in dict.fromkeys(r["method"] for r in recs):
            mine = [r for r in recs if r["setting"] == setting and r["method"] == m]
            per_angle = {}
            for a in dict.fromkeys(r["angle_deg"] for r in mine):
                ok = [r["ok"] for r in mine if r["angle_deg"] == a]
                per_angle[a] = (sum(ok), len(ok))
            good = [r for r in mine if r["ok"]]
            rows.append({"setting": setting, "method": m, "per_angle": per_angle,
                         "ok": sum(r["ok"] for r in mine), "n": len(mine),
                         "median_time_s": float(np.median([r["time_s"] for r in mine])),
                         "median_rot_err_deg": float(np.median([r["rot_err_deg"] for r in good])) if good else None,
                         "median_trans_err_m": float(np.median([r["trans_err_m"] for r in good])) if good else None})
    return rows


def bench_markdown(bench: dict) -> str:
    lines = ["# Indoor fragment registration (Redwood)", "",
             bench["success"] + f"; {bench['trials']} trials per pair and angle; times include preprocessing.", ""]
    for name, note in bench["notes"].items():
        lines.append(f"- `{name}`: {note}")
    lines.append("")
    for pair in [None, *bench["notes"]]:
        sub = {**bench, "records": [r for r in bench["records"] if pair is None or r["pair"] == pair]}
        rows = summary_rows(sub)
        angles = list(rows[0]["per_angle"])
        lines += [f"## {'all pairs' if pair is None else pair}", "",
                  "| setting | method | " + " | ".join(f"{a} deg" for a in angles)
                  + " | all | median time | median error of successes |",
                  "|---|---|" + "---|" * (len(angles) + 3)]
        for r in rows:
            cells = [f"{ok}/{n}" for ok, n in r["per_angle"].values()]
            err = (f"{r['median_rot_err_deg']:.2f} deg, {100 * r['median_trans_err_m']:.1f} cm"
                   if r["median_rot_err_deg"] is not None else "-")
            lines.append(f"| {r['setting']} | {r['method']} | " + " | ".join(cells)
                         + f" | {100 * r['ok'] / r['n']:.0f}% | {1000 * r['median_time_s']:.0f} ms | {err} |")
        lines.append("")
    return "\n".join(lines)
