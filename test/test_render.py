"""Pictures show what they are of: the tool's pixels where the tool is, the fluid's where it is."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from diffdesign_ros.physics import render
from diffdesign_ros.physics.tasks import load_task

SIZE = 480  # render._figure's default, in pixels
# The axes (figure fractions 0.02-0.98 x 0.02-0.93) hold the unit square with equal aspect:
# a square of the smaller side, centred horizontally.
SIDE = SIZE * (0.93 - 0.02)
TOP = SIZE * (1 - 0.93)


def pixel(x: float, y: float) -> tuple[int, int]:
    """Return the (column, row) of the data point (x, y)."""
    return int(round(SIZE / 2 + (x - 0.5) * SIDE)), int(round(TOP + (1 - y) * SIDE))


def window(img: np.ndarray, x: float, y: float, r: int = 3) -> np.ndarray:
    """Return the RGB pixels ``[n, 3]`` within r pixels of the data point (x, y)."""
    c, row = pixel(x, y)
    return img[row - r:row + r + 1, c - r:c + r + 1, :3].reshape(-1, 3).astype(int)


def is_tool(px: np.ndarray) -> np.ndarray:
    return px.max(1) < 80  # #111111

def is_fluid(px: np.ndarray) -> np.ndarray:
    return (px[:, 2] > px[:, 0] + 60) & (px[:, 2] > 120)  # #1f77b4

def is_white(px: np.ndarray) -> np.ndarray:
    return px.min(1) > 235


@pytest.fixture(scope='module')
def scene():
    task = load_task('contain')
    rng = np.random.default_rng(0)
    fluid = np.array([0.25, 0.6]) + rng.uniform(-0.04, 0.04, size=(400, 2))
    tool = np.array([[[0.55, 0.85], [0.95, 0.85]]])  # one horizontal segment
    return task, fluid, tool


def test_a_png_has_the_tool_and_the_fluid_where_they_are(scene, tmp_path):
    task, fluid, tool = scene
    path = render.save_png(tmp_path / 'state.png', task, fluid, tool, 1)
    img = np.asarray(Image.open(path).convert('RGB'))
    assert img.shape[:2] == (SIZE, SIZE)
    assert is_tool(window(img, 0.75, 0.85)).any()
    assert not is_tool(window(img, 0.75, 0.75)).any()  # 0.1 below the tool: no tool
    assert is_fluid(window(img, 0.25, 0.6)).mean() > 0.3
    assert not is_fluid(window(img, 0.75, 0.6)).any()
    assert is_white(window(img, 0.08, 0.95)).all()  # nothing drawn there


def test_a_gif_shows_the_fluid_moving(scene, tmp_path):
    task, fluid, tool = scene
    frames = np.stack([fluid + [dx, 0.0] for dx in np.linspace(0.0, 0.4, 5)])
    path = render.save_gif(tmp_path / 'roll.gif', task, frames, tool, 1, stride=1)
    gif = Image.open(path)
    assert gif.n_frames == 5
    gif.seek(0)
    first = np.asarray(gif.convert('RGB'))
    gif.seek(4)
    last = np.asarray(gif.convert('RGB'))
    assert is_fluid(window(first, 0.25, 0.6)).mean() > 0.3
    assert not is_fluid(window(last, 0.25, 0.6)).any()
    assert is_fluid(window(last, 0.65, 0.6)).mean() > 0.3
    assert is_tool(window(first, 0.75, 0.85)).any() and is_tool(window(last, 0.75, 0.85)).any()


def test_bad_frames_are_refused(scene, tmp_path):
    task, fluid, tool = scene
    with pytest.raises(ValueError, match='frames must have shape'):
        render.save_gif(tmp_path / 'x.gif', task, fluid, tool, 1)
    with pytest.raises(ValueError, match='stride'):
        render.save_gif(tmp_path / 'x.gif', task, fluid[None], tool, 1, stride=0)
