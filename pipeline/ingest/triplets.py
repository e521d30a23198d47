"""Triplets (t-k, t, t+k) chosen by time, not by frame count, and the static-camera filter."""
from __future__ import annotations

import numpy as np

GAP_TOLERANCE = 0.3  # a neighbour whose real gap misses the target step by more than 30 % is no neighbour


def select_triplets(timestamps: np.ndarray, dt: float, tolerance: float = GAP_TOLERANCE) -> np.ndarray:
    """(M, 3) frame indices [prev, center, next]: for every frame, the frames nearest to t - dt and t + dt.

    Timestamps must be increasing. Centres without both neighbours inside the tolerance are left out.
    """
    t = np.asarray(timestamps, dtype=np.float64)
    if len(t) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    centre = np.arange(len(t))
    prev = _nearest(t, t - dt)
    nxt = _nearest(t, t + dt)
    ok = (prev < centre) & (nxt > centre)
    ok &= np.abs((t - t[prev]) - dt) <= tolerance * dt
    ok &= np.abs((t[nxt] - t) - dt) <= tolerance * dt
    return np.stack([prev[ok], centre[ok], nxt[ok]], axis=1).astype(np.int64)


def sample_frames(timestamps: np.ndarray, dt: float, tolerance: float = GAP_TOLERANCE) -> np.ndarray:
    """Frame indices one triplet step apart, from the first frame on: each next one is the frame nearest to the
    last one's time + dt, as `select_triplets` picks a centre's next frame. Where no frame lies within the
    tolerance of that time (the recording has a gap) the first frame after the gap is taken; the sequence ends
    when no frame is left that late."""
    t = np.asarray(timestamps, dtype=np.float64)
    picks = [0] if len(t) else []
    while picks:
        target = t[picks[-1]] + dt
        k = int(_nearest(t, np.array([target]))[0]) if len(t) > 1 else 0
        if abs(t[k] - target) > tolerance * dt:  # a gap, or the end
            k = int(np.searchsorted(t, target - tolerance * dt))
            if k >= len(t):
                break
        picks.append(k)
    return np.array(picks, dtype=np.int64)


def _nearest(t: np.ndarray, targets: np.ndarray) -> np.ndarray:
    j = np.clip(np.searchsorted(t, targets), 1, len(t) - 1)
    left_closer = np.abs(targets - t[j - 1]) <= np.abs(t[j] - targets)
    return np.where(left_closer, j - 1, j)


def relative_motion(poses: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation angle (degrees) between camera-to-world poses a[i] and b[i]; NaN if unknown."""
    rel = np.linalg.inv(poses[a]) @ poses[b]
    trans = np.linalg.norm(rel[:, :3, 3], axis=1)
    cos = np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)
    return trans, np.degrees(np.arccos(cos))


def static_mask(poses: np.ndarray, triplets: np.ndarray, min_trans: float, min_rot_deg: float) -> np.ndarray:
    """True for triplets whose camera moved less than both thresholds between centre and either neighbour.

    Triplets with an unknown pose are not called static (nothing says they are).
    """
    if len(triplets) == 0:
        return np.zeros(0, dtype=bool)
    static = np.zeros(len(triplets), dtype=bool)
    for side in (0, 2):
        trans, rot = relative_motion(poses, triplets[:, 1], triplets[:, side])
        static |= (trans < min_trans) & (rot < min_rot_deg)
    return static
