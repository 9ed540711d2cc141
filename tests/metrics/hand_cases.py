"""Small official-format builders for the forecasting metric's hand-made cases."""

from __future__ import annotations

import sys

import numpy as np
from oracle_cases import max_cell_difference, official

from v4c_env.metrics.forecasting import evaluate
from v4c_env.taxonomy import CATEGORIES

STEPS = np.arange(1, 7)[:, None] * 0.5


def gt_frames(tracks: dict, num_frames: int, ego=(0.0, 0.0), log="log") -> dict:
    """tracks: {track_id: (name, {frame: (x, y)})} -> {log: [frame, ...]}."""
    frames = []
    for f in range(num_frames):
        rows = [(tid, name, pos[f]) for tid, (name, pos) in tracks.items() if f in pos]
        n = len(rows)
        frames.append(
            {
                "translation_m": np.array([[x, y, 0.0] for _, _, (x, y) in rows]).reshape(n, 3),
                "size": np.ones((n, 3)),
                "yaw": np.zeros(n),
                "velocity_m_per_s": np.zeros((n, 3)),
                "label": np.array([CATEGORIES.index(name) for _, name, _ in rows], dtype=np.int64),
                "name": np.array([name for _, name, _ in rows], dtype=str).reshape(n),
                "track_id": np.array([tid for tid, _, _ in rows], dtype=str).reshape(n),
                "ego_translation_m": np.tile([ego[0], ego[1], 0.0], (n, 1)),
                "timestamp_ns": ts(f),
                "seq_id": log,
            }
        )
    return {log: frames}


def ts(f: int) -> int:
    return 10**9 + 500_000_000 * f


def agent(xy, modes, scores=None, det=1.0, name="REGULAR_VEHICLE"):
    modes = np.asarray(modes, dtype=np.float64).reshape(-1, 6, 2)
    k = len(modes)
    return {
        "prediction_m": modes,
        "score": np.full(k, 1.0 / k) if scores is None else np.asarray(scores, dtype=np.float64),
        "detection_score": det,
        "current_translation_m": np.asarray(xy, dtype=np.float64),
        "name": name,
    }


def path(points, k=None):
    """(6, 2) trajectory from a list of up to 6 points, padded with the last one."""
    pts = [tuple(p) for p in points]
    pts += [pts[-1]] * (6 - len(pts))
    return np.array(pts, dtype=np.float64)


def cell(result, profile, name="REGULAR_VEHICLE"):
    return result.cells[profile][name]


def check_against_official(preds, gt, top_k=5):
    if "av2" not in sys.modules:
        try:
            import av2.evaluation.forecasting.eval  # noqa: F401
        except ImportError:
            return
    # The official code needs every ground-truth frame in the predictions (KeyError otherwise);
    # ours reads a missing one as no forecast.
    full = {log: {f["timestamp_ns"]: [] for f in frames} for log, frames in gt.items()}
    for log, frames in preds.items():
        full[log].update(frames)
    ref = official(full, gt, top_k, 50)
    assert max_cell_difference(evaluate(preds, gt, top_k=top_k).cells, ref) <= 1e-9


def good_case():
    tracks = {"A": ("REGULAR_VEHICLE", {f: (10.0, 0.0) for f in range(3)})}
    gt = gt_frames(tracks, 3)
    preds = {"log": {ts(0): [agent((10, 0), [path([(10, 0)])] * 5), agent((12, 0), [path([(12, 0)])] * 5)]}}
    return preds, gt
