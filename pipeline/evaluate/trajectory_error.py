"""Trajectory errors with evo's definitions, the TUM benchmark's association and monodepth2's snippet ATE.

Poses are camera-to-world 4x4 matrices; positions are their translations. Written here rather than imported:
evo is a large tool with plotting and ROS dependencies, and these are a few lines each (tests check them against
evo itself where it installs).
"""
from __future__ import annotations

import numpy as np
from simvodis_data.pipeline.errors import UsageError

STATS = ("rmse", "mean", "median", "std", "min", "max", "sse")
ALIGNMENTS = ("se3", "sim3", "scale", "none")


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


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Rotation R, translation t and scale c minimising sum ||y - (c R x + t)||^2 for points x, y (N, 3)
    (Umeyama 1991; evo's umeyama_alignment). ValueError when the points do not span a plane."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    mx, my = x.mean(0), y.mean(0)
    var_x = np.sum((x - mx) ** 2) / len(x)
    U, D, Vt = np.linalg.svd((y - my).T @ (x - mx) / len(x))
    if np.count_nonzero(D > np.finfo(D.dtype).eps) < 2:
        raise UsageError("degenerate trajectory: its positions do not span a plane, so no alignment exists")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    c = float(np.trace(np.diag(D) @ S) / var_x) if with_scale else 1.0
    return R, my - c * R @ mx, c


def align(estimate: np.ndarray, reference: np.ndarray, mode: str = "sim3") -> tuple[np.ndarray, dict]:
    """The estimate's poses moved onto the reference's by Umeyama on the positions, as evo aligns them:
    se3 (rotation + translation), sim3 (and scale), scale (the Sim(3) fit's scale alone, about the origin), none."""
    if mode not in ALIGNMENTS:
        raise UsageError(f"--align must be one of {', '.join(ALIGNMENTS)}, got {mode!r}")
    poses = np.array(estimate, np.float64)
    if mode == "none":
        return poses, {"mode": mode}
    R, t, c = umeyama(poses[:, :3, 3], np.asarray(reference)[:, :3, 3], with_scale=mode != "se3")
    poses[:, :3, 3] *= c
    if mode != "scale":
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        poses = T @ poses
    return poses, {"mode": mode, "scale": c, **({} if mode == "scale" else {"rotation": R.tolist(), "translation": t.tolist()})}


def statistics(errors: np.ndarray) -> dict[str, float]:
    """evo's statistics of an error array (std is the population std)."""
    e = np.asarray(errors, np.float64)
    return {"rmse": float(np.sqrt(np.mean(e ** 2))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e)), "sse": float(np.sum(e ** 2))}


def ape_translation(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per pose: the distance between the estimated and the reference positions (evo's APE, translation part)."""
    return np.linalg.norm(np.asarray(estimate)[:, :3, 3] - np.asarray(reference)[:, :3, 3], axis=1)


def rpe_pairs(poses: np.ndarray, delta: float, metres: bool = False) -> np.ndarray:
    """evo's consecutive pairs (i, j): every `delta` frames, or, with `metres`, from each pose to the first one
    at least `delta` metres further along the path (starting at pose 0)."""
    if not metres:
        ids = np.arange(0, len(poses), int(delta))
    else:
        ids, path = [0], 0.0
        steps = np.linalg.norm(np.diff(np.asarray(poses)[:, :3, 3], axis=0), axis=1)
        for k, step in enumerate(steps, start=1):
            path += float(step)
            if path >= delta:
                ids.append(k)
                path = 0.0
        ids = np.array(ids)
    return np.stack([ids[:-1], ids[1:]], 1) if len(ids) > 1 else np.zeros((0, 2), np.int64)


def rpe_translation(estimate: np.ndarray, reference: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Per pair (i, j): ||t(E)|| with E = inv(inv(Q_i) Q_j) inv(P_i) P_j (evo's RPE, translation part)."""
    P, Q = np.asarray(estimate), np.asarray(reference)
    i, j = pairs[:, 0], pairs[:, 1]
    rel_p = np.linalg.inv(P[i]) @ P[j]
    rel_q = np.linalg.inv(Q[i]) @ Q[j]
    return np.linalg.norm((np.linalg.inv(rel_q) @ rel_p)[:, :3, 3], axis=1)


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
