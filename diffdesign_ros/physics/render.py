"""Pictures of the environment: a state to PNG, a rollout to GIF (matplotlib + Pillow)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from PIL import Image  # noqa: E402

from diffdesign_ros.physics.tasks import Task  # noqa: E402

FLUID = '#1f77b4'
TOOL = '#111111'
OBSTACLE = '#8c564b'
GOAL = '#2ca02c'


def draw_state(ax, task: Task, positions: np.ndarray, segments: np.ndarray,
               n_tool_segments: int, title: str = '') -> None:
    """Draw fluid ``[N, 2]``, tool and obstacle ``segments`` ``[K, 2, 2]`` and the goal region."""
    ax.clear()
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect('equal')
    ax.set_xticks([])
    ax.set_yticks([])
    for left, right, bottom, top in task.current_reward_boxes:
        # A degenerate (point) reward box is drawn as a small square around the point.
        w, h = max(right - left, 0.02), max(top - bottom, 0.02)
        cx, cy = (left + right) / 2, (bottom + top) / 2
        ax.add_patch(Rectangle((cx - w / 2, cy - h / 2), w, h, facecolor=GOAL, alpha=0.18,
                               edgecolor=GOAL, lw=1.0))
    goals = task.goal_points()
    ax.scatter(goals[:, 0], goals[:, 1], s=2, c=GOAL, alpha=0.6, linewidths=0)
    # Line width in points that matches the capsule diameter 2 r in data units.
    fig = ax.figure
    width_pt = 2 * task.sim.tool_radius * ax.get_window_extent().width / fig.dpi * 72
    width_pt = max(width_pt, 1.0)
    tools, obstacles = segments[:n_tool_segments], segments[n_tool_segments:]
    if len(obstacles):
        ax.add_collection(LineCollection(obstacles, colors=OBSTACLE, linewidths=width_pt,
                                         capstyle='round'))
    ax.add_collection(LineCollection(tools, colors=TOOL, linewidths=width_pt,
                                     capstyle='round'))
    ax.scatter(positions[:, 0], positions[:, 1], s=3, c=FLUID, linewidths=0)
    if title:
        ax.set_title(title, fontsize=9)


def _figure(size_px: int = 480):
    dpi = 100
    fig, ax = plt.subplots(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.02, top=0.93)
    return fig, ax


def save_png(path: str | Path, task: Task, positions: np.ndarray, segments: np.ndarray,
             n_tool_segments: int, title: str = '') -> Path:
    """Render one state to a PNG file and return its path."""
    fig, ax = _figure()
    draw_state(ax, task, positions, segments, n_tool_segments, title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def figure_frame(fig) -> Image.Image:
    """Rasterise a matplotlib figure to a 64-colour palette image (one GIF frame)."""
    buf = io.BytesIO()
    fig.savefig(buf, format='png')
    buf.seek(0)
    return Image.open(buf).convert('P', palette=Image.ADAPTIVE, colors=64)


def write_gif(path: str | Path, images: list[Image.Image], fps: int) -> Path:
    """Write ``images`` as an endlessly looping GIF at ``fps``; return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps),
                   loop=0, optimize=False)
    return path


def save_gif(path: str | Path, task: Task, frames: np.ndarray, segments: np.ndarray,
             n_tool_segments: int, *, stride: int = 2, fps: int = 25, title: str = '') -> Path:
    """Render frames ``[F, N, 2]`` of one rollout to an animated GIF and return its path."""
    if frames.ndim != 3 or len(frames) == 0:
        raise ValueError(f'frames must have shape [F, N, 2] with F >= 1, got {frames.shape}')
    if stride < 1:
        raise ValueError(f'stride must be >= 1, got {stride}')
    fig, ax = _figure()
    images = []
    idx = list(range(0, len(frames), stride))
    if idx[-1] != len(frames) - 1:
        idx.append(len(frames) - 1)
    for f in idx:
        label = f'{title}  frame {f}/{len(frames) - 1}'.strip()
        draw_state(ax, task, frames[f], segments, n_tool_segments, label)
        images.append(figure_frame(fig))
    plt.close(fig)
    return write_gif(path, images, fps)
