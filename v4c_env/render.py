"""Bird's-eye-view rendering of the environment's current frame (`render_mode="rgb_array"`).

Map polylines in grey, ground-truth boxes in green, tracks in blue, the previous step's forecasts in
orange (the top-scored mode thicker), all in the ego frame with the ego at the centre, heading right.
"""

from __future__ import annotations

import numpy as np

SIZE_PX = 512
VIEW_M = 60.0


def _corners(boxes: np.ndarray) -> np.ndarray:
    """(n, 5, 2) closed BEV rectangles of (n, >=5) boxes x, y, length, width, yaw (ego frame)."""
    x, y, length, width, yaw = (boxes[:, i] for i in range(5))
    dx = np.array([1, 1, -1, -1, 1]) * 0.5
    dy = np.array([1, -1, -1, 1, 1]) * 0.5
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    px = x[:, None] + c * dx * length[:, None] - s * dy * width[:, None]
    py = y[:, None] + s * dx * length[:, None] + c * dy * width[:, None]
    return np.stack([px, py], axis=-1)


def render_frame(env) -> np.ndarray:
    """(SIZE_PX, SIZE_PX, 3) uint8 image of `env`'s current frame."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from v4c_env.env import _to_ego

    scene = env.scene
    sweep = env._sweep
    ego_xy, ego_yaw = env._ego_pose(sweep)
    fig = Figure(figsize=(SIZE_PX / 100, SIZE_PX / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(-VIEW_M, VIEW_M)
    ax.set_ylim(-VIEW_M, VIEW_M)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_facecolor("white")

    if env._map is not None:
        points, mask, _ = env._map
        near = np.linalg.norm(points - ego_xy, axis=-1).min(axis=1) < VIEW_M * 1.5
        for line in _to_ego(points[near], ego_xy, ego_yaw):
            ax.plot(line[:, 0], line[:, 1], color="0.8", lw=0.6)

    def draw(boxes_city: np.ndarray, color: str, lw: float) -> None:
        if not len(boxes_city):
            return
        local = np.zeros((len(boxes_city), 5))
        local[:, :2] = _to_ego(boxes_city[:, :2], ego_xy, ego_yaw)
        local[:, 2:4] = boxes_city[:, 3:5]
        local[:, 4] = boxes_city[:, 6] - ego_yaw
        for c in _corners(local):
            ax.plot(c[:, 0], c[:, 1], color=color, lw=lw)

    gt = scene.valid[sweep]
    draw(scene.boxes[sweep, gt], "tab:green", 1.2)
    draw(env._tracks.boxes, "tab:blue", 0.8)
    if env._episode_predictions:
        last = env._episode_predictions[-1]
        for traj, score in zip(_to_ego(last.trajectories, ego_xy, ego_yaw), last.mode_scores):
            best = int(np.argmax(score))
            for k, mode in enumerate(traj):
                ax.plot(mode[:, 0], mode[:, 1], color="tab:orange", lw=1.5 if k == best else 0.5)
    ax.plot([0], [0], marker=">", color="k", ms=8)
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3]
    return np.ascontiguousarray(image, dtype=np.uint8)
