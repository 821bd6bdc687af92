"""The Warp MLS-MPM solver agrees with its plain NumPy reference (``physics/mpm_numpy.py``).

Both run the same algorithm in float32 from the same state, B = 2 scenes per task. On x86-64
they agree bit for bit (no fused multiply-adds in Warp's CPU build), but the tolerances below
only assume agreement to rounding, so that the test also holds where a compiler rounds
differently. The horizons are chosen from the measured growth of a one-ulp perturbation of the
positions with the fluid on the tool: about 2e-7 after 50 substeps, 3e-6 after 300 and 6e-5
after 1000. Hence positions must agree to 1e-5 after SHORT = 50 substeps and to 1e-4 after
LONG = 300 (some 30 to 50 times the rounding-driven divergence, far below what any change to
the physics gives; the particles move about 0.05 and 0.3 over these horizons). Longer
horizons would test chaos, not the code.

The comparison starts once the fluid is on the tool (after LEAD Warp substeps from the task's
initial state, the state is copied to the reference), so the collider band, friction and walls
are all in play; a hand-made stress scene covers the particle projection and the branches
that task rollouts rarely reach.
"""

import numpy as np
import pytest

from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.mpm_numpy import NumpyMPMSolver, closest_on_segment
from diffdesign_ros.physics.mpm_warp import MPMSolver
from diffdesign_ros.physics.tasks import load_task

B = 2
LEAD = 500  # substeps (0.2 s): the fluid has fallen onto the tool
SHORT, LONG = 50, 300
ATOL_SHORT, ATOL_LONG = 1e-5, 1e-4


def _solvers(task, designs=None, n=None):
    designs = task.flat_design(B) if designs is None else designs
    n = task.initial_positions().shape[0] if n is None else n
    seg = collider_segments(task, designs)
    warp = MPMSolver(task.sim, B, n, task.particle_volume())
    ref = NumpyMPMSolver(task.sim, B, n, task.particle_volume())
    return warp, warp.colliders(seg), ref, ref.colliders(seg)


def _assert_agree(w_state, r_state, atol, what):
    for field in ('x', 'v', 'J'):
        a, b = getattr(w_state, field).numpy(), getattr(r_state, field)
        tol = atol if field == 'x' else atol * 100  # v ~ x / dt in size; J ~ 1
        np.testing.assert_allclose(b, a, rtol=0, atol=tol, err_msg=f'{what}: {field}')


def _compare(warp, w_col, w_state, ref, r_col, r_state, what):
    warp.advance(w_state, w_col, SHORT)
    ref.advance(r_state, r_col, SHORT)
    _assert_agree(w_state, r_state, ATOL_SHORT, f'{what} after {SHORT} substeps')
    warp.advance(w_state, w_col, LONG - SHORT)
    ref.advance(r_state, r_col, LONG - SHORT)
    _assert_agree(w_state, r_state, ATOL_LONG, f'{what} after {LONG} substeps')
    assert np.isfinite(r_state.x).all()


@pytest.mark.parametrize(('name', 'design'), [
    ('contain', 'flat'), ('contain', 'random'), ('obstacle', 'random')])
def test_solvers_agree_with_fluid_on_the_tool(name, design):
    task = load_task(name)
    designs = task.random_design(B, seed=0) if design == 'random' else task.flat_design(B)
    warp, w_col, ref, r_col = _solvers(task, designs)
    np.testing.assert_allclose(r_col.node_d, w_col.node_d.numpy(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(r_col.node_n, w_col.node_n.numpy(), rtol=0, atol=1e-6)
    w_state = warp.init_state(task.initial_positions())
    warp.advance(w_state, w_col, LEAD)
    start = w_state.positions()
    r_state = w_state.to_numpy()
    _compare(warp, w_col, w_state, ref, r_col, r_state, f'{name}/{design}')
    assert np.abs(r_state.x - start).max() > 0.1  # the fluid really moved over the horizon


def test_solvers_agree_in_a_stress_scene():
    # Hand-made colliders that reach the branches a task rollout rarely does: a horizontal
    # segment exactly on grid row j = 22 (nodes on a centre line are stopped), a narrow V whose
    # apex capsules overlap (particles there need the second projection sweep), particles that
    # start inside capsules, and a downward start speed of 12 > vmax = 10 (speed cap). Scene 1
    # lists the segments in reverse order and also moves sideways. A one-ulp perturbation grows
    # to 1.4e-6 after one substep here (projection out of a capsule), 2e-6 after 50 and 1.4e-5
    # after 300: still well inside the tolerances.
    task = load_task('contain')
    s = (np.arange(16) + 0.5) / 16 * 0.08
    gx, gy = np.meshgrid(0.46 + s, 0.45 + s)
    apex = np.stack([0.5 + np.linspace(-0.004, 0.004, 16), np.linspace(0.401, 0.43, 16)], 1)
    pos = np.concatenate([np.stack([gx.ravel(), gy.ravel()], axis=1), apex])
    row = 22 / task.sim.n_grid
    seg0 = np.array([[[0.3, row], [0.7, row]],  # on grid row 22
                     [[0.46, 0.5], [0.5, 0.4]], [[0.5, 0.4], [0.54, 0.5]]])  # the V
    seg = np.stack([seg0, seg0[::-1]])
    warp, _, ref, _ = _solvers(task, n=len(pos))
    w_col, r_col = warp.colliders(seg), ref.colliders(seg)
    assert (np.square(r_col.node_n).sum(-1) < 0.25).sum() > 0  # nodes on a centre line
    p = pos.astype(np.float32)[:, None, :]
    a, b = r_col.seg_a[0], r_col.seg_b[0]
    cx, cy = closest_on_segment(p[..., 0], p[..., 1], a[:, 0], a[:, 1], b[:, 0], b[:, 1])
    inside = np.hypot(p[..., 0] - cx, p[..., 1] - cy) < task.sim.tool_radius
    assert (inside.sum(axis=1) == 2).sum() > 0  # in both apex capsules
    v0 = np.zeros((B, len(pos), 2), np.float32)
    v0[..., 1] = -12.0
    v0[1, :, 0] = 3.0
    w_state, r_state = warp.init_state(pos), ref.init_state(pos)
    w_state.v.assign(v0)
    r_state.v[...] = v0
    assert np.hypot(v0[..., 0], v0[..., 1]).min() > warp.vmax
    _compare(warp, w_col, w_state, ref, r_col, r_state, 'stress scene')


def test_solvers_agree_without_colliders():
    task = load_task('contain')
    warp, w_col, ref, r_col = _solvers(task)
    empty = np.zeros((B, 0, 2, 2))
    w_col, r_col = warp.colliders(empty), ref.colliders(empty)
    w_state = warp.init_state(task.initial_positions())
    r_state = ref.init_state(task.initial_positions())
    _compare(warp, w_col, w_state, ref, r_col, r_state, 'contain/no colliders')
