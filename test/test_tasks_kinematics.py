"""Task table, design validation, forward kinematics and energy (no simulation)."""

import numpy as np
import pytest
import torch

from diffdesign_ros.physics import available_tasks, load_task
from diffdesign_ros.physics.energy import energy, kernel_mmd2, rbf_energy
from diffdesign_ros.physics.kinematics import collider_segments, tool_segments, tool_vertices

TASKS = ('contain', 'contain_shift', 'ramp', 'obstacle', 'bimodal', 'multitool')


def test_task_table_has_the_papers_tasks():
    assert set(TASKS) <= set(available_tasks())
    for name in TASKS:
        t = load_task(name)
        assert t.sim.frames == 150
        assert t.lower.shape == t.upper.shape == (t.design_dim,)
        assert np.all(t.lower < t.upper)
        assert len(t.param_names) == t.design_dim


def test_design_dimensions_follow_the_table():
    assert load_task('contain').design_dim == 16
    assert load_task('contain_shift').design_dim == 18
    assert load_task('ramp').design_dim == 16
    assert load_task('obstacle').design_dim == 18
    assert load_task('bimodal').design_dim == 18
    mt = load_task('multitool')
    assert mt.design_dim == 32 and mt.tool.n_tools == 16 and mt.tool.length == 0.1


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown task 'nope'.*contain"):
        load_task('nope')


@pytest.mark.parametrize('bad, pattern', [
    (np.zeros((1, 15)), 'design length 15'),
    (np.zeros(16), r'shape \[B, 16\]'),
    (np.zeros((0, 16)), 'empty batch'),
    (np.full((1, 16), np.nan), 'NaN or inf'),
    (np.array([[np.inf] + [0.0] * 15]), 'theta_0 is inf'),
    (np.array([[0.0] * 15 + [2.0]]), 'theta_15 = 2 is outside its bounds'),
    (np.array([['a'] * 16]), 'numeric'),
])
def test_bad_designs_raise_value_errors_naming_the_problem(bad, pattern):
    with pytest.raises(ValueError, match=pattern):
        load_task('contain').validate_designs(bad)


def test_out_of_bounds_shift_is_not_clipped():
    t = load_task('contain_shift')
    d = t.flat_design(2)
    d[1, -1] = t.upper[-1] + 0.01
    with pytest.raises(ValueError, match='design 1 parameter shift_y'):
        t.validate_designs(d)


def test_goal_moves_the_reward_box_and_points_rigidly():
    t = load_task('contain')
    moved = t.with_goal((0.4, 0.25))
    assert moved.current_reward_boxes[0] == pytest.approx((0.3, 0.5, 0.15, 0.35))
    np.testing.assert_allclose(moved.goal_points() - t.goal_points(), [[-0.1, 0.05]] * 64,
                               atol=1e-12)
    assert moved.goal_in_distribution()
    assert not t.with_goal((0.8, 0.25)).goal_in_distribution()
    with pytest.raises(ValueError, match='outside the unit domain'):
        t.with_goal((0.95, 0.2))
    with pytest.raises(ValueError, match='no goal parameter'):
        load_task('ramp').with_goal((0.5, 0.2))


def test_goal_points_lie_in_the_reward_boxes_and_follow_the_seed():
    for name in TASKS:
        t = load_task(name)
        g = t.goal_points()
        inside = np.zeros(len(g), bool)
        for left, right, bottom, top in t.current_reward_boxes:
            inside |= ((g[:, 0] >= left - 1e-12) & (g[:, 0] <= right + 1e-12)
                       & (g[:, 1] >= bottom - 1e-12) & (g[:, 1] <= top + 1e-12))
        assert inside.all(), name
        np.testing.assert_array_equal(g, t.goal_points())


def test_kinematics_keeps_segment_lengths_and_joints_connected():
    for name in ('contain', 'obstacle', 'bimodal'):
        t = load_task(name)
        d = torch.as_tensor(t.random_design(8, seed=1))
        v = tool_vertices(t, d)  # [B, 1, S + 1, 2]
        lengths = (v[:, :, 1:] - v[:, :, :-1]).norm(dim=-1)
        torch.testing.assert_close(lengths, torch.full_like(lengths, t.tool.segment_length))
        shift = d[:, -2:] if t.shift else torch.zeros(8, 2, dtype=d.dtype)
        torch.testing.assert_close(v[:, 0, 0], torch.as_tensor(t.tool.anchor) + shift)
        seg = tool_segments(t, d)
        torch.testing.assert_close(seg[:, 1:, 0], seg[:, :-1, 1])  # joints are shared points


def test_flat_designs_are_flat_tools_below_the_fluid():
    for name in TASKS:
        t = load_task(name)
        seg = collider_segments(t, t.flat_design(1))[0, :t.tool.n_segments]
        assert np.allclose(seg[..., 1], t.tool.anchor[1])
        fluid_bottom = min(b[2] for b in t.fluid_boxes)
        assert seg[..., 1].max() < fluid_bottom
    mt = load_task('multitool')
    seg = collider_segments(mt, mt.flat_design(1))[0]
    assert seg[:, :, 0].min() == pytest.approx(0.15) and seg[:, :, 0].max() == pytest.approx(1.0)


def test_multitool_design_is_per_tool_shift():
    t = load_task('multitool')
    d = t.flat_design(1)
    d[0, 2 * 5:2 * 5 + 2] = (0.1, -0.2)
    seg = collider_segments(t, d)[0]
    base = collider_segments(t, t.flat_design(1))[0]
    np.testing.assert_allclose(seg[5] - base[5], [[0.1, -0.2], [0.1, -0.2]], atol=1e-12)
    np.testing.assert_allclose(np.delete(seg, 5, 0), np.delete(base, 5, 0))


def test_kinematics_is_differentiable():
    t = load_task('contain_shift')
    d = torch.as_tensor(t.random_design(2, seed=3), dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: tool_segments(t, x), (d,))


def test_obstacles_are_static_colliders():
    t = load_task('obstacle')
    seg = collider_segments(t, t.random_design(3, seed=0))
    assert seg.shape == (3, 16 + 4, 2, 2)
    np.testing.assert_array_equal(seg[0, 16:], seg[2, 16:])


def test_energy_is_in_range_and_prefers_the_goal():
    t = load_task('contain')
    g = t.goal_points()
    at_goal = np.broadcast_to(g.mean(0), (1, 256, 2))
    far = np.broadcast_to([0.05, 0.95], (1, 256, 2))
    e = energy(t, np.concatenate([at_goal, far]))
    assert -1 <= e[0] < e[1] <= 0
    x = torch.tensor(at_goal, requires_grad=True)
    rbf_energy(x, torch.as_tensor(g), t.sigma).sum().backward()
    assert torch.isfinite(x.grad).all()
    with pytest.raises(ValueError, match=r'\[B, N, 2\]'):
        energy(t, np.zeros((256, 2)))


def test_kernel_mmd_is_a_permutation_invariant_bound_on_the_energy_error():
    rng = np.random.default_rng(4)
    x = torch.as_tensor(rng.uniform(0.1, 0.9, (3, 64, 2)))
    y = x + torch.as_tensor(rng.normal(0, 0.03, x.shape))
    perm = torch.as_tensor(rng.permutation(64))
    assert torch.allclose(kernel_mmd2(x, x, 0.1), torch.zeros(3, dtype=x.dtype), atol=1e-12)
    assert torch.allclose(kernel_mmd2(x, y, 0.1), kernel_mmd2(x, y[:, perm], 0.1))
    m2 = kernel_mmd2(x, y, 0.1)
    assert (m2 > 0).all()
    # |E(x) - E(y)| <= MMD(x, y) for every goal set, here each task's and random ones
    for name in ('contain', 'bimodal'):
        t = load_task(name)
        for goals in (t.goal_points(), rng.uniform(0, 1, (5, 2)), rng.uniform(0, 1, (1, 2))):
            g = torch.as_tensor(goals)
            gap = (rbf_energy(x, g, t.sigma) - rbf_energy(y, g, t.sigma)).abs()
            assert (gap <= kernel_mmd2(x, y, t.sigma).sqrt() + 1e-12).all()
    # different particle counts compare too (the bound needs no pairing)
    assert kernel_mmd2(x, y[:, :40], 0.1).shape == (3,)


#: Goals c drawn by the code that recorded the campaigns and held-out goals (pinned before the
#: draw moved into one Task method; the same RNG calls in the same order must give these).
PINNED_HELDOUT = {
    'contain': [(0.5846754425769654, 0.21714867096990007),
                (0.421214271041329, 0.16794613266160244),
                (0.45398709968549267, 0.1652109989670376)],
    'contain_shift': [(0.5846754425769654, 0.21714867096990007),
                      (0.421214271041329, 0.16794613266160244)],
}
PINNED_CAMPAIGN = [('contain-c000-cem-s0', (0.541089, 0.176979)),
                   ('contain-c001-cem-s0', (0.362292, 0.151653)),
                   ('contain_shift-c000-cem-s0', (0.593981, 0.241276)),
                   ('contain_shift-c001-cem-s0', (0.531991, 0.22295))]


def test_drawn_goals_are_the_recorded_ones():
    from diffdesign_ros.experiments.baselines import heldout_goals
    from diffdesign_ros.experiments.campaign import CampaignConfig, plan_campaign

    for name, goals in PINNED_HELDOUT.items():
        assert heldout_goals(name, len(goals), 4242) == goals
    plan = plan_campaign(CampaignConfig(goals_per_task=2))
    assert [(r.run_id, r.spec.goal) for r in plan] == PINNED_CAMPAIGN
