"""Trajectory errors with evo's definitions and options, the TUM benchmark's and evo's associations, and
monodepth2's snippet ATE.

Poses are camera-to-world 4x4 matrices; positions are their translations. Written here rather than imported:
evo is a large tool with plotting and ROS dependencies, and these are a few lines each (tests check them against
evo itself where it installs).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ...core.errors import UsageError

STATS = ("rmse", "mean", "median", "std", "min", "max", "sse")
ALIGNMENTS = ("se3", "sim3", "scale", "none")
ASSOCIATIONS = {"tum": 0.02, "evo": 0.01}  # --association -> its --max-dt default (evaluate_ate.py's; evo's --t_max_diff)
RELATIONS = {"trans": "m", "rot": "", "full": "", "angle_deg": "deg", "angle_rad": "rad", "point_distance": "m"}
DELTA_UNITS = ("frames", "m", "deg", "rad")
DELTA_SUFFIXES = {"": "frames", "f": "frames", "m": "m", "d": "deg", "deg": "deg", "r": "rad", "rad": "rad"}


class DegenerateTrajectory(UsageError):
    """Positions that span no plane: no alignment exists (evo refuses them too)."""


def associate(first: np.ndarray, second: np.ndarray, max_dt: float = 0.02, offset: float = 0.0) -> np.ndarray:
    """One-to-one pairs (i, j) of timestamps first[i] and second[j] + offset, as the TUM benchmark's
    evaluate_ate.py makes them: every pair closer than max_dt, taken greedily from the closest, each stamp used
    once; sorted by i. Both arrays must be increasing."""
    first, second = np.asarray(first, np.float64), np.asarray(second, np.float64) + offset
    lo = np.searchsorted(second, first - max_dt, side="left")
    hi = np.searchsorted(second, first + max_dt, side="right")
    i = np.repeat(np.arange(len(first)), hi - lo)
    j = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]) if len(first) else np.zeros(0, int)
    diff = np.abs(first[i] - second[j])
    keep = diff < max_dt
    i, j, diff = i[keep], j[keep], diff[keep]
    order = np.lexsort((second[j], first[i], diff))  # the reference sorts (diff, a, b) tuples
    used_i, used_j, pairs = set(), set(), []
    for k in order:  # greedy: a Python loop over a handful of candidates per stamp
        a, b = int(i[k]), int(j[k])
        if a not in used_i and b not in used_j:
            used_i.add(a)
            used_j.add(b)
            pairs.append((a, b))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def associate_nearest(reference: np.ndarray, estimate: np.ndarray, max_dt: float = 0.01,
                      offset: float = 0.0) -> np.ndarray:
    """Pairs (i, j) of reference[i] and estimate[j] + offset as evo's associate_trajectories makes them: each
    stamp of the file with fewer poses (the estimate when both have as many) takes its nearest stamp of the
    other within max_dt (inclusive, the earlier one on a tie), so a pose of the longer file may be used twice;
    sorted by the shorter file. Both arrays must be increasing."""
    reference, estimate = np.asarray(reference, np.float64), np.asarray(estimate, np.float64)
    estimate_longer = len(estimate) > len(reference)
    # the offset is added to the longer file's stamps (subtracted from the reference's), as evo adds it
    short, long = (reference, estimate + offset) if estimate_longer else (estimate, reference + -offset)
    inside = (short >= long[0] - max_dt) & (short <= long[-1] + max_dt)
    k = np.minimum(np.searchsorted(long, short, side="right"), len(long) - 1)
    above = long[k] - short
    below = np.where(k > 0, short - long[np.maximum(k - 1, 0)], np.inf)
    take_above = (above <= max_dt) & (above < below)
    take_below = ~take_above & (below <= max_dt) & (below <= above)
    keep = inside & (take_above | take_below)
    i, j = np.flatnonzero(keep), np.where(take_above, k, k - 1)[keep]
    return np.stack([i, j] if estimate_longer else [j, i], 1)


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation R, translation t and scale c minimising sum ||y - (c R x + t)||^2 for points x, y (N, 3)
    (Umeyama 1991; evo's umeyama_alignment). ValueError when the points do not span a plane."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    mx, my = x.mean(0), y.mean(0)
    # Each side in its own scaled frame (its largest centred coordinate 1): the sums of squares of positions near
    # 1e160 or 1e-160 would overflow or vanish, where the fit itself is well defined; c is scaled back at the end.
    sx, sy = float(np.abs(x - mx).max(initial=0)), float(np.abs(y - my).max(initial=0))
    if not (0 < sx < np.inf and 0 < sy < np.inf):
        raise DegenerateTrajectory("degenerate trajectory: its positions do not span a plane, so no alignment exists")
    xn, yn = (x - mx) / sx, (y - my) / sy
    var_x = np.sum(xn ** 2) / len(x)
    U, D, Vt = np.linalg.svd(yn.T @ xn / len(x))
    if np.count_nonzero(D > np.finfo(D.dtype).eps) < 2:
        raise DegenerateTrajectory("degenerate trajectory: its positions do not span a plane, so no alignment exists")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    c = float(np.trace(np.diag(D) @ S) / var_x * (sy / sx)) if with_scale else 1.0
    return R, my - c * R @ mx, c


def align(estimate: np.ndarray, reference: np.ndarray, mode: str = "sim3", n_to_align: int | None = None,
          origin: bool = False) -> tuple[np.ndarray, dict]:
    """The estimate's poses moved onto the reference's by Umeyama on the positions, as evo aligns them:
    se3 (rotation + translation), sim3 (and scale), scale (the Sim(3) fit's scale alone, about the origin), none;
    fitted on the first `n_to_align` poses (all by default). `origin` (evo's --align_origin, after a scale fit
    only): the estimate moved rigidly so that its first pose is the reference's."""
    if mode not in ALIGNMENTS:
        raise UsageError(f"--align must be one of {', '.join(ALIGNMENTS)}, got {mode!r}")
    if origin and mode in ("se3", "sim3"):
        raise UsageError(f"--align-origin replaces the Umeyama alignment: use it with --align none or scale, "
                         f"not {mode}")
    if n_to_align is not None and not 3 <= n_to_align <= len(estimate):
        raise UsageError(f"--n-to-align must be between 3 and the {len(estimate)} paired poses, got {n_to_align}")
    poses = np.array(estimate, np.float64)
    reference = np.asarray(reference, np.float64)
    info: dict = {"mode": mode}
    if mode != "none":
        n = len(poses) if n_to_align is None else n_to_align
        R, t, c = umeyama(poses[:n, :3, 3], reference[:n, :3, 3], with_scale=mode != "se3")
        poses[:, :3, 3] *= c
        info.update({"scale": c, "poses_aligned": n})
        if mode != "scale":
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            poses = T @ poses
            info.update({"rotation": R.tolist(), "translation": t.tolist()})
    if origin:
        to_origin = reference[0] @ se3_inverse(poses[0])
        poses = to_origin @ poses
        info["origin"] = to_origin.tolist()
    return poses, info


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) as evo inverts them: R^T and -R^T t (np.linalg.inv differs
    where a file's rotations are not exactly orthonormal, as KITTI's 9-digit ones are not)."""
    T = np.asarray(T, np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def statistics(errors: np.ndarray) -> dict[str, float]:
    """evo's statistics of an error array (std is the population std)."""
    e = np.asarray(errors, np.float64)
    return {"rmse": float(np.sqrt(np.mean(e ** 2))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e)), "sse": float(np.sum(e ** 2))}


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """Angle (rad) of each rotation matrix (..., 3, 3), through scipy's rotation vector as evo's so3_log_angle."""
    R = np.asarray(R, np.float64)
    return np.linalg.norm(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec(), axis=1).reshape(R.shape[:-2])


def _check_relation(relation: str) -> None:
    if relation not in RELATIONS:
        raise UsageError(f"--pose-relation must be one of {', '.join(RELATIONS)}, got {relation!r}")


def relation_errors(E: np.ndarray, relation: str) -> np.ndarray:
    """evo's error of each error pose E (N, 4, 4) for a pose relation (trans: ||t||; rot: ||R - I||_F;
    full: ||E - I||_F; angle_rad / angle_deg: the rotation angle)."""
    _check_relation(relation)
    if relation in ("trans", "point_distance"):
        return np.linalg.norm(E[:, :3, 3], axis=1)
    if relation == "rot":
        return np.linalg.norm(E[:, :3, :3] - np.eye(3), axis=(1, 2))
    if relation == "full":
        return np.linalg.norm(E - np.eye(4), axis=(1, 2))
    angles = rotation_angles(E[:, :3, :3])
    return np.rad2deg(angles) if relation == "angle_deg" else angles


def ape_errors(estimate: np.ndarray, reference: np.ndarray, relation: str = "trans") -> np.ndarray:
    """evo's APE per pose: for trans and point_distance ||t_est - t_ref||, otherwise of inv(P) Q."""
    _check_relation(relation)
    P, Q = np.asarray(estimate, np.float64), np.asarray(reference, np.float64)
    if relation in ("trans", "point_distance"):
        return np.linalg.norm(P[:, :3, 3] - Q[:, :3, 3], axis=1)
    return relation_errors(se3_inverse(P) @ Q, relation)


def rpe_pairs(poses: np.ndarray, delta: float, unit: str = "frames", all_pairs: bool = False,
              delta_tol: float = 0.1) -> np.ndarray:
    """evo's pose pairs (i, j) for a delta in frames, metres (of path) or degrees / radians (of rotation).
    Consecutive (default): from pose 0, each pair ends where the next starts, at the first pose whose path or
    summed rotation since the pair's start reaches delta. `all_pairs`: from every pose, the pose delta frames on,
    or the one whose path from it is nearest delta (kept within delta * delta_tol), or every later pose whose
    rotation from it is within delta +- delta * delta_tol."""
    if unit not in DELTA_UNITS:
        raise UsageError(f"RPE delta unit must be one of {', '.join(DELTA_UNITS)}, got {unit!r}")
    poses = np.asarray(poses, np.float64)
    if unit == "frames":
        pairs = _pairs_by_index(len(poses), int(delta), all_pairs)
    elif unit == "m":
        pairs = _pairs_by_path(poses[:, :3, 3], delta, delta * delta_tol, all_pairs)
    else:
        pairs = _pairs_by_angle(poses[:, :3, :3], delta, delta * delta_tol, unit == "deg", all_pairs)
    return np.asarray(pairs, np.int64).reshape(-1, 2)


def _pairs_by_index(n: int, delta: int, all_pairs: bool) -> np.ndarray:
    if all_pairs:
        i = np.arange(max(n - delta, 0))
        return np.stack([i, i + delta], 1)
    ids = np.arange(0, n, delta)
    return np.stack([ids[:-1], ids[1:]], 1)


def _pairs_by_path(xyz: np.ndarray, delta: float, tol: float, all_pairs: bool) -> np.ndarray:
    steps = np.linalg.norm(xyz[:-1] - xyz[1:], axis=1)
    if all_pairs:
        travelled = np.concatenate([[0.0], np.cumsum(steps)])
        pairs = []
        for i in range(len(travelled) - 1):  # evo's nearest-delta pick, argmin ties and all
            ahead = travelled[i + 1:] - travelled[i]
            k = int(np.argmin(np.abs(ahead - delta)))
            if np.abs(ahead[k] - delta) <= tol:
                pairs.append((i, k + i + 1))
        return np.array(pairs, np.int64).reshape(-1, 2)
    return _consecutive(steps, delta)


def _consecutive(steps: np.ndarray, delta: float) -> np.ndarray:
    """Pairs of consecutive ids: a pair closes at the first pose where the steps summed since its start reach
    delta (the sum restarts there). A loop: the restart makes it sequential, and it is over floats only."""
    ids, total = [0], 0.0
    for k, step in enumerate(steps.tolist(), start=1):
        total += step
        if total >= delta:
            ids.append(k)
            total = 0.0
    ids = np.array(ids)
    return np.stack([ids[:-1], ids[1:]], 1)


def _pairs_by_angle(R: np.ndarray, delta: float, tol: float, degrees: bool, all_pairs: bool) -> np.ndarray:
    bound = 180.0 if degrees else np.pi
    if not 0 <= delta <= bound:
        raise UsageError(f"an RPE delta angle must be within [0, {bound:g}] {'deg' if degrees else 'rad'}, got {delta:g}")
    if degrees:
        delta, tol = np.deg2rad(delta), np.deg2rad(tol)
    if not all_pairs:
        return _consecutive(rotation_angles(np.swapaxes(R[:-1], -1, -2) @ R[1:]), delta)
    rotations = Rotation.from_matrix(R)
    pairs = []
    for i in range(len(R) - 1):  # every later pose: O(N^2) rotations, in one scipy call per start
        angles = np.linalg.norm((rotations[i].inv() * rotations[i + 1:]).as_rotvec(), axis=1)
        j = np.flatnonzero((delta - tol <= angles) & (angles <= delta + tol)) + i + 1
        pairs += [(i, int(x)) for x in j]
    return np.array(pairs, np.int64).reshape(-1, 2)


def rpe_errors(estimate: np.ndarray, reference: np.ndarray, pairs: np.ndarray, relation: str = "trans") -> np.ndarray:
    """evo's RPE per pair (i, j): of E = inv(inv(Q_i) Q_j) inv(P_i) P_j, or for point_distance
    | ||q_i - q_j|| - ||p_i - p_j|| |."""
    _check_relation(relation)
    P, Q = np.asarray(estimate, np.float64), np.asarray(reference, np.float64)
    i, j = pairs[:, 0], pairs[:, 1]
    if relation == "point_distance":
        return np.abs(np.linalg.norm(Q[i, :3, 3] - Q[j, :3, 3], axis=1) - np.linalg.norm(P[i, :3, 3] - P[j, :3, 3], axis=1))
    rel_p = se3_inverse(P[i]) @ P[j]
    rel_q = se3_inverse(Q[i]) @ Q[j]
    return relation_errors(se3_inverse(rel_q) @ rel_p, relation)


def compute_ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> tuple[float, float]:
    """monodepth2's snippet ATE of paired positions (N, 3): the first points aligned, the scale
    s = sum(g . p) / sum(p^2), ATE = sqrt(sum ||s p - g||^2) / N (not an RMSE). Returns (ATE, s)."""
    g, p = np.asarray(gt_xyz, np.float64), np.asarray(pred_xyz, np.float64)
    p = p + (g[0] - p[0])
    norm = np.sum(p ** 2)
    s = float(np.sum(g * p) / norm) if norm > 0 else 0.0  # a prediction that never moves: no scale fits
    return float(np.sqrt(np.sum((s * p - g) ** 2)) / len(g)), s


def snippet_positions(steps: np.ndarray) -> np.ndarray:
    """Positions of a snippet chained from the identity by right-multiplication of its steps
    (monodepth2's dump_xyz): (n + 1, 3) for n steps."""
    T, out = np.eye(4), [np.zeros(3)]
    for step in np.asarray(steps, np.float64):
        T = T @ step
        out.append(T[:3, 3].copy())
    return np.stack(out)


def snippet_ates(pred_steps: np.ndarray, gt_steps: np.ndarray, length: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """ATE and scale of the snippet of `length` frames starting at every frame (the last ones shorter), from
    steps T_{k+1<-k} of prediction and ground truth (the same count)."""
    if len(pred_steps) != len(gt_steps):
        raise UsageError(f"{len(pred_steps)} predicted steps for {len(gt_steps)} ground-truth steps")
    if length < 2:
        raise UsageError("--snippet must be at least 2 frames")
    out = [compute_ate(snippet_positions(gt_steps[i:i + length - 1]), snippet_positions(pred_steps[i:i + length - 1]))
           for i in range(len(gt_steps))]
    out = np.array(out).reshape(-1, 2)
    return out[:, 0], out[:, 1]


# --- the errors of one paired trajectory, as both eval commands report them ----------------------------


def parse_delta(text: str) -> tuple[float, str]:
    """`--rpe-delta`: `N` (or `Nf`) frames, `Nm` metres, `Ndeg` (`Nd`) degrees, `Nrad` (`Nr`) radians
    -> (N, unit) with unit frames | m | deg | rad."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([a-z]*)\s*", str(text))
    unit = DELTA_SUFFIXES.get(match.group(2)) if match else None
    if unit is None or float(match.group(1)) <= 0 or (unit == "frames" and not float(match.group(1)).is_integer()):
        raise UsageError(f"--rpe-delta wants N frames (a positive integer), Nm metres, Ndeg degrees or Nrad "
                         f"radians (e.g. 10, 2m, 5deg), got {text!r}")
    return float(match.group(1)), unit


@dataclass(frozen=True)
class Metrics:
    """How APE and RPE are computed (evo's options: docs/EVAL.md)."""
    relation: str = "trans"  # --pose-relation, for APE and RPE
    all_pairs: bool = False
    delta_tol: float = 0.1  # relative, for all pairs by path or angle
    pairs_from_reference: bool = False
    n_to_align: int | None = None
    align_origin: bool = False


def trajectory_errors(estimate: np.ndarray, reference: np.ndarray, mode: str, delta: tuple[float, str],
                      metrics: Metrics = Metrics()) -> dict:
    """APE after alignment and RPE of paired camera-to-world poses, with evo's definitions and statistics."""
    if len(estimate) < 3:
        raise UsageError(f"{len(estimate)} paired poses: alignment and APE need at least 3")
    if not metrics.delta_tol >= 0:
        raise UsageError(f"--delta-tol must be 0 or more, got {metrics.delta_tol}")
    aligned, alignment = align(estimate, reference, mode, metrics.n_to_align, metrics.align_origin)
    ape = ape_errors(aligned, reference, metrics.relation)
    pairs = rpe_pairs(reference if metrics.pairs_from_reference else aligned, *delta, metrics.all_pairs,
                      metrics.delta_tol)
    if not len(pairs):
        raise UsageError(f"--rpe-delta {delta[0]:g} {delta[1]} gives no pose pairs on this trajectory")
    rpe = rpe_errors(aligned, reference, pairs, metrics.relation)
    unit = RELATIONS[metrics.relation]
    return {"alignment": alignment,
            "ape": {"relation": metrics.relation, "error_unit": unit, **statistics(ape)},
            "rpe": {"delta": delta[0], "unit": delta[1], "pairs": len(pairs), "all_pairs": metrics.all_pairs,
                    "relation": metrics.relation, "error_unit": unit, **statistics(rpe)},
            "_aligned": aligned, "_ape": ape}


def public_part(result: dict) -> dict:
    """A result without its arrays (the keys starting with _), as metrics.json holds it."""
    return {k: v for k, v in result.items() if not k.startswith("_")}
