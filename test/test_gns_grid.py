"""The GNS's coarse-grid branch: transfers, scene separation, growth from a file without it."""

from dataclasses import replace

import pytest
import torch

from diffdesign_ros.learned.grid import (
    GridBranch,
    cell_corners,
    grid_to_particles,
    particles_to_grid,
)
from diffdesign_ros.learned.model import GNS, GNSConfig, grow
from diffdesign_ros.learned.simulator import rollout_tensor
from diffdesign_ros.physics.tasks import load_task

BOX = (0.05, 0.95, 0.1, 0.9)


def _points(b=3, n=50, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(b, n, 2, generator=gen, dtype=torch.float64)
    # a few outside the cell-centre lattice and outside the box: clamped, never lost
    x[:, 0] = torch.tensor([0.0, 1.0], dtype=torch.float64)
    x[:, 1] = torch.tensor([BOX[0], BOX[3]], dtype=torch.float64)
    return x


def test_every_point_deposits_its_mass_in_its_own_scene():
    x, res = _points(), 7
    idx, w = cell_corners(x, BOX, res)
    assert torch.allclose(w.view(3, 50, 4).sum(-1), torch.ones(3, 50, dtype=torch.float64))
    assert bool((w >= 0).all())
    mass = particles_to_grid(torch.ones(3, 50, 1, dtype=torch.float64), idx, w, res)
    assert mass.shape == (3, 1, res, res)
    assert torch.allclose(mass.sum((1, 2, 3)), torch.full((3,), 50.0, dtype=torch.float64))
    # scene 1 alone gives scene 1's grid: scenes never share cells
    idx1, w1 = cell_corners(x[1:2], BOX, res)
    alone = particles_to_grid(torch.ones(1, 50, 1, dtype=torch.float64), idx1, w1, res)
    assert torch.allclose(alone[0], mass[1])


def test_grid_to_particles_interpolates_a_linear_field_exactly():
    res = 6
    xlo, xhi, ylo, yhi = BOX
    centres_x = xlo + (torch.arange(res, dtype=torch.float64) + 0.5) * (xhi - xlo) / res
    centres_y = ylo + (torch.arange(res, dtype=torch.float64) + 0.5) * (yhi - ylo) / res
    field = 0.3 + 2.0 * centres_x[None, :] - 1.5 * centres_y[:, None]  # [y, x]
    grid = field[None, None].repeat(2, 1, 1, 1)
    gen = torch.Generator().manual_seed(1)
    # points inside the lattice of cell centres, where bilinear interpolation is exact
    lo = torch.tensor([centres_x[0], centres_y[0]], dtype=torch.float64)
    hi = torch.tensor([centres_x[-1], centres_y[-1]], dtype=torch.float64)
    x = lo + (hi - lo) * torch.rand(2, 40, 2, generator=gen, dtype=torch.float64)
    idx, w = cell_corners(x, BOX, res)
    got = grid_to_particles(grid, idx, w, 40)[..., 0]
    assert torch.allclose(got, 0.3 + 2.0 * x[..., 0] - 1.5 * x[..., 1], atol=1e-12)


def test_branch_is_differentiable_in_positions_and_latents():
    torch.manual_seed(0)
    branch = GridBranch(latent=5, res=8, layers=2, channels=3).double()
    x = _points(b=2, n=30).requires_grad_(True)
    v = torch.randn(2, 30, 5, dtype=torch.float64, requires_grad=True)
    out = branch(v, x, BOX)
    assert out.shape == (2, 30, 5)
    gx, gv = torch.autograd.grad(out.square().sum(), (x, v))
    assert torch.isfinite(gx).all() and torch.isfinite(gv).all()
    assert gx.abs().sum() > 0 and gv.abs().sum() > 0


def test_grid_config_is_checked():
    for bad in ({'grid_res': 1}, {'grid_res': -4}, {'grid_res': 8, 'grid_layers': 0},
                {'grid_res': 8, 'grid_channels': 0}):
        with pytest.raises(ValueError, match='grid'):
            GNSConfig(**bad)


def test_grid_grown_onto_a_model_without_one_starts_as_the_identity_and_learns():
    cfg = GNSConfig(latent=8, mp_steps=2, radius=0.02, frame_stride=50, history=2,
                    type_embed=4)
    torch.manual_seed(0)
    src = GNS(cfg).eval()  # float32, as grow returns
    src.vel_std.fill_(0.01)
    src.acc_std.fill_(0.002)
    big = grow(src, replace(cfg, grid_res=8, grid_layers=2, grid_channels=4))
    task = load_task('contain')
    d = torch.as_tensor(task.random_design(2, seed=3), dtype=torch.float32)
    with torch.no_grad():
        a, _ = rollout_tensor(src, task, d, n_steps=2)
        b, _ = rollout_tensor(big.eval(), task, d, n_steps=2)
    assert torch.equal(a, b)
    final, _ = rollout_tensor(big, task, d, n_steps=2)
    final.square().sum().backward()
    assert float(big.grid.out.weight.grad.abs().sum()) > 0  # not a dead branch
    # a file that has a grid cannot be given another one
    with pytest.raises(ValueError, match='cannot grow'):
        grow(big, replace(big.cfg, grid_res=16))


def test_grid_passes_grown_start_as_the_identity_learn_and_are_checked():
    cfg = GNSConfig(latent=8, mp_steps=2, radius=0.02, frame_stride=50, history=2,
                    type_embed=4, grid_res=8, grid_layers=2, grid_channels=4)
    torch.manual_seed(0)
    src = GNS(cfg).eval()
    src.vel_std.fill_(0.01)
    src.acc_std.fill_(0.002)
    two = grow(src, replace(cfg, grid_passes=2))
    assert len(two.grid_more) == 1
    task = load_task('contain')
    d = torch.as_tensor(task.random_design(2, seed=3), dtype=torch.float32)
    with torch.no_grad():
        a, _ = rollout_tensor(src, task, d, n_steps=2)
        b, _ = rollout_tensor(two.eval(), task, d, n_steps=2)
    assert torch.equal(a, b)  # the trained pass is copied, the new one adds zero
    assert torch.equal(two.grid.out.weight, src.grid.out.weight)
    final, _ = rollout_tensor(two, task, d, n_steps=2)
    final.square().sum().backward()
    assert float(two.grid_more[0].out.weight.grad.abs().sum()) > 0  # not a dead branch
    # with trained weights in the second pass, the model computes something else
    with torch.no_grad():
        two.grid_more[0].out.weight.normal_(0, 1.0)
        c, _ = rollout_tensor(two.eval(), task, d, n_steps=2)
    assert not torch.equal(a, c)
    with pytest.raises(ValueError, match='cannot grow'):  # passes only grow
        grow(two, cfg)
    with pytest.raises(ValueError, match='grid_passes'):  # one pass per message-passing step
        GNSConfig(mp_steps=2, grid_res=8, grid_passes=3)
    with pytest.raises(ValueError, match='grid_passes'):
        GNSConfig(grid_res=8, grid_passes=0)
    with pytest.raises(ValueError, match='needs a grid branch'):  # not silently ignored
        GNSConfig(mp_steps=2, grid_passes=2)
