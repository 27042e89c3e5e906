"""``flockmap bench registration``: ICP, RANSAC-FPFH+ICP, FGR+ICP and PSO->ICP on the same trials.

Cases: the Stanford bunny under random-axis rotations in three bins (0-30, 30-90, 90-180 deg)
with a random translation (up to half its diagonal per axis) and Gaussian noise (0.5% of the
diagonal); the Redwood fragment pair and the real LiDAR pair, their source turned about its
centroid by a rotation from the same bins on top of the pair's reference transform. Success:
rotation error < 5 deg and translation error < 5% of the target's diagonal. Every method runs
on exactly the same inputs; times include each method's own preprocessing.

The LiDAR pair's reference is the one shipped with it (small_gicp's registration result). The
Redwood pair ships without ground truth: its reference is computed here once, as the best of
five RANSAC-FPFH+ICP runs refined by a fine point-to-plane ICP, and reported with its fitness.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flockmap.geometry import se3
from flockmap.io.clouds import read_points
from flockmap.registration.registrars import RegistrationParams, diagonal, register

BINS = ((0.0, 30.0), (30.0, 90.0), (90.0, 180.0))
METHODS = ("icp", "ransac", "fgr", "pso-icp")


@dataclass
class Pair:
    name: str
    source: np.ndarray
    target: np.ndarray
    T_ref: np.ndarray  # T_target_source of the unperturbed pair
    synthetic: bool  # True: source is a transformed copy of the target (the bunny)
    note: str = ""


def load_pairs(data_root: Path | None, datasets: tuple[str, ...] | None = None) -> list[Pair]:
    """The benchmark's pairs found under ``data_root`` (only ``datasets``, when given)."""
    if data_root is None:
        return []
    wanted = (lambda name: datasets is None or name in datasets)
    base = data_root / "registration_pairs"
    pairs: list[Pair] = []
    bunny = base / "stanford_bunny" / "bun_zipper_res3.ply"
    if bunny.is_file() and wanted("bunny"):
        pts, _ = read_points(bunny)
        pairs.append(Pair("bunny", pts, pts, np.eye(4), True))
    frag = base / "open3d_feature_no_gt"
    if (frag / "cloud_bin_0.pcd").is_file() and wanted("redwood-fragments"):
        src, _ = read_points(frag / "cloud_bin_0.pcd")
        tgt, _ = read_points(frag / "cloud_bin_1.pcd")
        T_ref, fit = redwood_reference(src, tgt)
        pairs.append(Pair("redwood-fragments", src, tgt, T_ref, False, f"computed reference, ICP fitness {fit:.3f}"))
    lidar = base / "lidar_small_gicp"
    if (lidar / "T_target_source.txt").is_file() and wanted("lidar-pair"):
        src, _ = read_points(lidar / "source.ply")
        tgt, _ = read_points(lidar / "target.ply")
        pairs.append(Pair("lidar-pair", src, tgt, np.loadtxt(lidar / "T_target_source.txt"), False,
                          "reference: small_gicp's registration"))
    return pairs


def redwood_reference(src: np.ndarray, tgt: np.ndarray) -> tuple[np.ndarray, float]:
    fine = RegistrationParams(icp_voxel=1.0 / 300, icp_iterations=100)
    best = max((register("ransac", src, tgt, seed=s) for s in range(5)), key=lambda r: r.fitness)
    refined = register("icp", src, tgt, fine, T_init=best.T_target_source)
    return refined.T_target_source, refined.fitness


def make_trial(pair: Pair, lo: float, hi: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(source points, T_target_source ground truth) for one trial."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = se3.so3_exp(axis * np.radians(rng.uniform(lo, hi)))
    diag = diagonal(pair.target)
    if pair.synthetic:
        T_gt = se3.make_T(R, rng.uniform(-0.5, 0.5, 3) * diag)
        src = se3.transform_points(se3.inv(T_gt), pair.target) + rng.normal(0.0, 0.005 * diag, pair.target.shape)
        return src[rng.permutation(len(src))], T_gt
    c = pair.source.mean(axis=0)
    P = se3.make_T(R, c - R @ c)  # turn the source about its centroid
    return se3.transform_points(P, pair.source), pair.T_ref @ se3.inv(P)


def run_bench(data_root: Path | None, trials: int = 30, methods=METHODS, seed: int = 0, progress: bool = True,
              params: RegistrationParams = RegistrationParams(), datasets: tuple[str, ...] | None = None) -> dict:
    pairs = load_pairs(data_root, datasets)
    cases = []
    total = len(pairs) * len(BINS) * trials * len(methods)
    bar = tqdm(total=total, desc="bench", unit="reg", disable=not progress, leave=False)
    for pi, pair in enumerate(pairs):
        diag = diagonal(pair.target)
        for bi, (lo, hi) in enumerate(BINS):
            rng = np.random.default_rng([seed, zlib.crc32(pair.name.encode()), bi])  # trials do not depend on
            # which other pairs are present
            stats = {m: ([], []) for m in methods}
            for k in range(trials):
                src, T_gt = make_trial(pair, lo, hi, rng)
                for m in methods:
                    t0 = time.perf_counter()
                    res = register(m, src, pair.target, params, seed=k)
                    dt = time.perf_counter() - t0
                    te, re = se3.pose_error(T_gt, res.T_target_source)
                    stats[m][0].append(bool(te < 0.05 * diag and re < 5.0))
                    stats[m][1].append(dt)
                    bar.update()
            for m in methods:
                ok, times = stats[m]
                cases.append({"dataset": pair.name, "bin": f"{lo:.0f}-{hi:.0f}", "method": m, "trials": trials,
                              "success_rate": float(np.mean(ok)), "median_time_s": float(np.median(times))})
    bar.close()
    return {"cases": cases, "notes": {p.name: p.note for p in pairs if p.note},
            "success": "rotation error < 5 deg and translation error < 5% of the target's diagonal"}


def bench_markdown(bench: dict) -> str:
    rows = ["# Registration benchmark", "", bench["success"] + "; times include preprocessing.", ""]
    datasets = list(dict.fromkeys(c["dataset"] for c in bench["cases"]))
    methods = list(dict.fromkeys(c["method"] for c in bench["cases"]))
    for ds in datasets:
        note = bench["notes"].get(ds)
        rows += [f"## {ds}" + (f" ({note})" if note else ""), "",
                 "| bin [deg] | " + " | ".join(f"{m} success / median ms" for m in methods) + " |",
                 "|---|" + "---|" * len(methods)]
        for b in dict.fromkeys(c["bin"] for c in bench["cases"] if c["dataset"] == ds):
            cells = []
            for m in methods:
                c = next(c for c in bench["cases"] if c["dataset"] == ds and c["bin"] == b and c["method"] == m)
                cells.append(f"{100 * c['success_rate']:.0f}% / {1000 * c['median_time_s']:.0f}")
            rows.append(f"| {b} | " + " | ".join(cells) + " |")
        rows.append("")
    return "\n".join(rows)
