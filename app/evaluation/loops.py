"""Accepted loop closures judged against the ground truth: which ones are false.

The rule: a chi-square gate on each loop edge's own information
------------------------------------------------------------------
A loop ``T_i_j`` (keyframe j registered onto keyframe i) went into the pose graph with a 6x6
information ``L`` ([rotation, translation], right perturbation; ``flockmap.mapping.pose_graph``).
Its error against the ground truth's relative pose is that edge's own residual::

    xi = Log(inv(T_i_j) @ T_i_j_true)          (gtsam localCoordinates, the BetweenFactor's error)
    chi2 = xi^T L xi

and the loop is **false** when ``chi2 > chi2_6(p)``, p = :data:`FALSE_LOOP_PROBABILITY` = 0.999
(22.46 for 6 dof: the probability the EKF's NIS gate uses by default, ``ekf.nis_gate_probability``).

Why this rather than one fixed distance (it was 0.5 m / 2 deg for LiDAR, 0.05 m / 2 deg for RGB-D)
or a multiple of the map voxel: the graph weighs a loop by exactly this ``L``, so a loop whose
truth lies outside its own 99.9 % region pulls the graph somewhere its stated certainty does not
cover; that is what a false loop costs. The bound so scales with each loop's registration (its
geometry, its residual, the back end's ``loop_info_scale`` / ``info_scale``) without a distance
per sensor. Note what it also means: an edge at the right place whose information is far too
confident counts as false (it is, to the graph), and raising the information scale tightens the
gate. ``gate_trans_m`` in each pair says what the gate means in metres: the translation error (at
zero rotation error) that reaches it along the edge's least certain direction.

Measured (the back ends' default information): the simulated 50 m LiDAR tour, 2 loops, chi2
1.02 and 0.86 (errors 7.5 and 9.4 mm, 0.12 and 0.03 deg; gate_trans_m 0.072 and 0.053 m); the
whole simulated RGB-D loop (320x240, seed 1), 1 loop, chi2 10.1 (0.77 mm, 0.04 deg;
gate_trans_m 1.7 mm: the RGB-D edges claim millimetres). On the ICL-NUIM frames, against Open3D's
estimate (a reference, not ground truth), the two ORB loops reach chi2 62 and 715 (4.7 and 21 mm).
The back end records each accepted edge's information in ``stats.accepted_info``
(``flockmap.mapping.keyframe_graph``).
"""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.stats import chi2 as _chi2

from flockmap.geometry import se3

#: A loop whose ground-truth error is beyond this quantile of its edge's chi-square (6 dof) is false.
FALSE_LOOP_PROBABILITY = 0.999


def loop_gate(probability: float = FALSE_LOOP_PROBABILITY) -> float:
    """The chi-square (6 dof) value a loop's ground-truth error may reach: 22.46 at 0.999."""
    return float(_chi2.ppf(probability, df=6))


def loop_chi2(T_i_j: np.ndarray, T_i_j_true: np.ndarray, information: np.ndarray) -> float:
    """``xi^T L xi`` with ``xi = Log(inv(T_i_j) @ T_i_j_true)`` ([rot, trans], as the edge's own error)."""
    xi = gtsam.Pose3(np.asarray(T_i_j, dtype=np.float64)).localCoordinates(
        gtsam.Pose3(np.asarray(T_i_j_true, dtype=np.float64)))
    return float(xi @ np.asarray(information, dtype=np.float64) @ xi)


def gate_translation_m(information: np.ndarray, gate: float) -> float:
    """The pure translation error that reaches ``gate`` along the least certain direction of ``L``."""
    L_tt = np.asarray(information, dtype=np.float64)[3:, 3:]
    return float(np.sqrt(gate / max(np.linalg.eigvalsh(0.5 * (L_tt + L_tt.T))[0], 1e-300)))


def loop_audit(result, probability: float = FALSE_LOOP_PROBABILITY) -> dict:
    """Accepted loops, judged by the ground truth when the run has it.

    ``result`` needs ``backend`` (``keyframes``, ``stats``: ``accepted_pairs``, ``accepted_T``,
    ``accepted_info``, ``loops_accepted``, ``loops_rejected``), ``gt`` (a trajectory indexed like
    the run's frames, or None) and ``stats.map_rebuilds``. Returns ``{"accepted", "rejected",
    "keyframes", "map_rebuilds", "pairs": [{"keyframes", "frames", "gt_error_m", "gt_error_deg",
    "chi2", "gate_trans_m", "false"}], "false", "bound"}``; ``false`` and the per-pair errors are
    null without ground truth, ``bound`` names the rule (see the module docstring).
    """
    backend, st = result.backend, result.backend.stats
    gate = loop_gate(probability)
    gt = result.gt.poses if result.gt is not None else None
    infos = getattr(st, "accepted_info", None) or [None] * len(st.accepted_pairs)
    pairs, false = [], 0 if gt is not None else None
    for (i, j), T_i_j, L in zip(st.accepted_pairs, st.accepted_T, infos):
        fi, fj = backend.keyframes[i].frame_index, backend.keyframes[j].frame_index
        entry = {"keyframes": [i, j], "frames": [fi, fj], "gt_error_m": None, "gt_error_deg": None,
                 "chi2": None, "gate_trans_m": None if L is None else gate_translation_m(L, gate), "false": None}
        if gt is not None:
            if L is None:
                raise ValueError(f"loop {i}-{j}: the back end recorded no information for it (stats.accepted_info)")
            T_true = se3.relative(gt[fi], gt[fj])
            trans, rot = se3.pose_error(T_true, T_i_j)
            c = loop_chi2(T_i_j, T_true, L)
            entry.update(gt_error_m=trans, gt_error_deg=rot, chi2=c, false=bool(c > gate))
            false += int(c > gate)
        pairs.append(entry)
    return {"accepted": st.loops_accepted, "rejected": st.loops_rejected, "keyframes": len(backend.keyframes),
            "map_rebuilds": result.stats.map_rebuilds, "pairs": pairs, "false": false,
            "bound": {"rule": "chi2 of the ground-truth error under the loop edge's information", "dof": 6,
                      "probability": probability, "gate": gate}}
