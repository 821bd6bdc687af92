"""Learned GNS simulator: graph, invariances, kinematics, batching, gradients, weights files."""

import os
import platform
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from diffdesign_ros.learned.graph import brute_force_graph, radius_graph
from diffdesign_ros.learned.model import (
    GNS,
    TOOL,
    GNSConfig,
    fluid_density,
    fluid_pairs,
    grow,
    limit_density,
)
from diffdesign_ros.learned.simulator import (
    LearnedSimulator,
    load_weights,
    rollout_final,
    rollout_tensor,
    save_weights,
    scene_geometry,
    walls,
)
from diffdesign_ros.malloc import OPERATOR_ENV, OPT_OUT_ENV, retain_freed_memory
from diffdesign_ros.physics.energy import energy
from diffdesign_ros.physics.kinematics import tool_segments, tool_vertices
from diffdesign_ros.physics.tasks import load_task

TINY = GNSConfig(latent=8, mp_steps=2, radius=0.02, frame_stride=2, history=2, type_embed=4,
                 kinematic_spacing=0.01)
# the same with the coarse-grid branch (learned/grid.py), randomly initialised, so it acts
TINY_GRID = replace(TINY, grid_res=8, grid_layers=2, grid_channels=4)
# and a grid pass after every message-passing step
TINY_GRID2 = replace(TINY_GRID, grid_passes=2)
BOTH = pytest.mark.parametrize('cfg', [TINY, TINY_GRID, TINY_GRID2],
                               ids=['particles', 'grid', 'grid2'])


def tiny_model(dtype=torch.float64, cfg=TINY, seed=0) -> GNS:
    torch.manual_seed(seed)
    m = GNS(cfg)
    # statistics of the order of the real data (displacements per learned step)
    m.vel_std.fill_(0.01)
    m.acc_std.fill_(0.002)
    m.acc_mean.copy_(torch.tensor([0.0, -0.001]))
    return m.to(dtype).eval()


def edge_set(s, r):
    return set(zip(s.tolist(), r.tolist(), strict=True))


def test_radius_graph_matches_brute_force():
    gen = torch.Generator().manual_seed(0)
    pos = torch.rand(3, 200, 2, generator=gen) * 0.3 + 0.2
    pos[1] += 5.0  # scenes far apart and overlapping ones must both stay separate
    for nr in (200, 150):
        s, r = radius_graph(pos, 0.03, n_receivers=nr)
        sb, rb = brute_force_graph(pos, 0.03, n_receivers=nr)
        assert edge_set(s, r) == edge_set(sb, rb)
        assert len(s) > 0
        assert (s // 200 == r // 200).all()  # no edge between scenes
        assert ((r % 200) < nr).all()


def test_radius_graph_with_clumps_and_empty_neighbourhoods():
    """Cells of very different occupancy (a clump, sparse nodes, isolated ones), no edges."""
    gen = torch.Generator().manual_seed(1)
    pos = torch.rand(2, 300, 2, generator=gen)
    pos[:, :120] = 0.5 + 0.004 * torch.rand(2, 120, 2, generator=gen)  # 120 nodes in one cell
    s, r = radius_graph(pos, 0.02, n_receivers=250)
    sb, rb = brute_force_graph(pos, 0.02, n_receivers=250)
    assert edge_set(s, r) == edge_set(sb, rb)
    assert (r[1:] >= r[:-1]).all()  # sorted by receiver
    far = torch.tensor([[[0.1, 0.1], [0.9, 0.9], [0.1, 0.9]]])
    s, r = radius_graph(far, 0.05)
    assert len(s) == len(r) == 0


@BOTH
def test_translation_of_whole_scene_changes_nothing(cfg):
    task = load_task('contain')
    m = tiny_model(cfg=cfg)
    d = torch.as_tensor(task.random_design(2, seed=1))
    kin, kt, segs = scene_geometry(task, d, TINY.kinematic_spacing)
    x0 = torch.as_tensor(task.initial_positions())
    gen = torch.Generator().manual_seed(1)
    hist = x0[None, :, None].repeat(2, 1, 3, 1) + 0.002 * torch.randn(
        2, len(x0), 3, 2, generator=gen, dtype=torch.float64)
    # bring the tool next to the fluid so that fluid-tool edges and collider features matter
    shift_tool = torch.tensor([0.0, 0.14], dtype=torch.float64)
    kin, segs = kin + shift_tool, segs + shift_tool
    box = walls(task)
    a = m(hist, kin, kt, segs, box)
    off = torch.tensor([0.3137, -0.271], dtype=torch.float64)
    box2 = (box[0] + 0.3137, box[1] + 0.3137, box[2] - 0.271, box[3] - 0.271)
    b = m(hist + off, kin + off, kt, segs + off, box2)
    assert torch.allclose(a, b, atol=1e-9)
    # ... while moving the walls alone (what the model should see) changes the prediction
    c = m(hist, kin, kt, segs, (box[0] + 0.2, box[1], box[2] + 0.45, box[3]))
    assert not torch.allclose(a, c, atol=1e-6)


@pytest.mark.parametrize('name', ['contain_shift', 'obstacle', 'multitool'])
def test_kinematic_particles_follow_the_design_exactly(name):
    task = load_task(name)
    d = torch.as_tensor(task.random_design(3, seed=2), dtype=torch.float64)
    kin, kt, segs = scene_geometry(task, d, 0.01)
    tool = tool_segments(task, d)
    n_tool = int((kt == TOOL).sum())
    assert torch.equal(segs[:, :tool.shape[1]], tool)
    # every tool particle lies on its segment, and the segment ends are particles
    per = n_tool // tool.shape[1]
    pts = kin[:, :n_tool].reshape(3, tool.shape[1], per, 2)
    assert torch.allclose(pts[:, :, 0], tool[:, :, 0], atol=1e-12)
    assert torch.allclose(pts[:, :, -1], tool[:, :, 1], atol=1e-12)
    ab = tool[:, :, None, 1] - tool[:, :, None, 0]
    ap = pts - tool[:, :, None, 0]
    cross = ab[..., 0] * ap[..., 1] - ab[..., 1] * ap[..., 0]
    assert cross.abs().max() < 1e-12
    if task.tool.kind == 'chain':
        v = tool_vertices(task, d)[:, 0]
        assert torch.allclose(pts[:, :, 0], v[:, :-1], atol=1e-12)
    # obstacle particles do not move with the design
    if n_tool < kin.shape[1]:
        assert torch.equal(kin[0, n_tool:], kin[2, n_tool:])


@BOTH
def test_batch_equals_loop(cfg):
    task = load_task('contain_shift')
    m = tiny_model(torch.float32, cfg=cfg)
    d = torch.as_tensor(task.random_design(4, seed=3), dtype=torch.float32)
    with torch.no_grad():
        batch, _ = rollout_tensor(m, task, d, n_steps=6)
        loop = torch.cat([rollout_tensor(m, task, d[i:i + 1], n_steps=6)[0] for i in range(4)])
    assert torch.allclose(batch, loop, atol=1e-6)


def _contact_design(task):
    d = np.zeros(task.design_dim)
    d[0] = np.pi / 4  # a straight tool at 45 degrees runs under the fluid's corner
    return d


@BOTH
def test_gradients_finite_and_match_finite_differences(cfg):
    task = load_task('contain')
    m = tiny_model(torch.float64, cfg=cfg)
    base = torch.as_tensor(_contact_design(task))[None]

    def e_of(x):
        final, _ = rollout_tensor(m, task, x, n_steps=3)
        return energy(task, final)

    x = base.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(e_of(x).sum(), x)
    assert torch.isfinite(g).all()
    assert g.abs().sum() > 0
    eps = 1e-6
    with torch.no_grad():
        for j in (0, 3):
            dx = torch.zeros_like(base)
            dx[0, j] = eps
            fd = (e_of(base + dx) - e_of(base - dx)) / (2 * eps)
            assert abs(float(fd[0]) - float(g[0, j])) <= 1e-4 * abs(float(fd[0])) + 1e-9
    # with gradient checkpointing the gradient is the same
    x2 = base.clone().requires_grad_(True)
    final, _ = rollout_tensor(m, task, x2, n_steps=3, checkpoint=True)
    (g2,) = torch.autograd.grad(energy(task, final).sum(), x2)
    assert torch.allclose(g, g2, atol=1e-12)


@BOTH
@pytest.mark.parametrize('task_name', ['contain', 'obstacle'])
def test_reverse_sweep_equals_one_autograd_graph(cfg, task_name):
    """rollout_final: the same final state and design gradients as backprop through one graph."""
    task = load_task(task_name)
    m = tiny_model(torch.float64, cfg=cfg).requires_grad_(False)
    d = torch.as_tensor(task.random_design(3, seed=1))
    d[0] = torch.as_tensor(_contact_design(task))
    weights = torch.tensor([[1.0], [-2.0], [0.5]], dtype=torch.float64)  # per-design weights

    def grad(final, x):
        (g,) = torch.autograd.grad((energy(task, final) * weights[:, 0]).sum(), x)
        return g

    x = d.clone().requires_grad_(True)
    ref, _ = rollout_tensor(m, task, x, n_steps=5)
    g_ref = grad(ref, x)
    x2 = d.clone().requires_grad_(True)
    out = rollout_final(m, task, x2, n_steps=5)
    assert torch.equal(out, ref.detach())
    g = grad(out, x2)
    assert g.abs().sum() > 0
    assert torch.allclose(g, g_ref, rtol=1e-10, atol=1e-14)
    # each design's gradient depends on its own rollout only (batch equals loop)
    x3 = d[1:2].clone().requires_grad_(True)
    (g1,) = torch.autograd.grad(energy(task, rollout_final(m, task, x3, n_steps=5)).sum(), x3)
    assert torch.allclose(g1 * weights[1, 0], g[1:2], rtol=1e-10, atol=1e-14)


def test_reverse_sweep_refuses_what_it_cannot_differentiate():
    task = load_task('contain')
    m = tiny_model(torch.float64)  # trainable: the sweep would drop the parameters' gradients
    x = torch.as_tensor(task.random_design(1, seed=0)).requires_grad_(True)
    with pytest.raises(ValueError, match='trainable parameters'):
        rollout_final(m, task, x, n_steps=2)
    with torch.no_grad():  # no gradient asked for: nothing to drop
        assert rollout_final(m, task, x, n_steps=2).shape == (1, len(task.initial_positions()), 2)
    m.requires_grad_(False)
    (g,) = torch.autograd.grad(energy(task, rollout_final(m, task, x, n_steps=2)).sum(), x,
                               create_graph=True)
    with pytest.raises(RuntimeError):  # a second derivative is an error, never silent
        torch.autograd.grad(g.sum(), x)


def test_learned_simulator_api(tmp_path):
    path = save_weights(tmp_path / 'w.pt', tiny_model(torch.float32,
                                                      cfg=replace(TINY, frame_stride=50)))
    sim = LearnedSimulator(path)
    assert sim.name == 'learned'
    task = load_task('ramp')
    d = task.random_design(3, seed=4)
    roll = sim.rollout(task, d, return_frames=True)
    assert roll.final_positions.shape == (3, len(task.initial_positions()), 2)
    assert roll.frames.shape[:2] == (task.sim.frames // 50 + 1, 3)
    e = sim.energy(task, d)
    e2, g = sim.energy_and_grad(task, d)
    assert e.shape == (3,) and g.shape == (3, task.design_dim)
    assert np.allclose(e, e2, atol=1e-6)
    assert np.isfinite(g).all()
    assert not any(p.requires_grad for p in sim.model.parameters())  # frozen
    sim.checkpoint = False  # one autograd graph instead of the reverse sweep: same numbers
    e3, g3 = sim.energy_and_grad(task, d)
    assert np.array_equal(e2, e3)
    assert np.allclose(g, g3, rtol=1e-4, atol=1e-6 * np.abs(g).max())
    with pytest.raises(ValueError, match='outside its bounds'):
        sim.energy(task, task.upper[None] + 1.0)


def test_bad_weights_files_give_clear_errors(tmp_path):
    with pytest.raises(ValueError, match='not found'):
        LearnedSimulator(tmp_path / 'missing.pt')
    junk = tmp_path / 'junk.pt'
    junk.write_bytes(b'this is not a torch file')
    with pytest.raises(ValueError, match='not a readable GNS weights file'):
        load_weights(junk)
    other = tmp_path / 'other.pt'
    torch.save({'hello': torch.zeros(2)}, other)
    with pytest.raises(ValueError, match='format tag'):
        load_weights(other)
    good = save_weights(tmp_path / 'good.pt', tiny_model(torch.float32))
    blob = torch.load(good, weights_only=True)
    blob['config']['latent'] = 12  # tensors no longer fit the config
    torch.save(blob, tmp_path / 'mismatch.pt')
    with pytest.raises(ValueError, match='does not match'):
        load_weights(tmp_path / 'mismatch.pt')
    blob = torch.load(good, weights_only=True)
    blob['state_dict']['decoder.0.weight'][0, 0] = float('nan')
    torch.save(blob, tmp_path / 'nan.pt')
    with pytest.raises(ValueError, match='NaN'):
        load_weights(tmp_path / 'nan.pt')
    blob = torch.load(good, weights_only=True)
    blob['version'] = 99
    torch.save(blob, tmp_path / 'v99.pt')
    with pytest.raises(ValueError, match='version'):
        load_weights(tmp_path / 'v99.pt')


def _clump(b=2, n=80, seed=0):
    """``b`` scenes of ``n`` fluid particles: a dense clump plus a loose, uncompressed row."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.empty(b, n, 2, dtype=torch.float64)
    x[:, :60] = 0.5 + 0.004 * torch.rand(b, 60, 2, generator=gen, dtype=torch.float64)
    x[:, 60:, 0] = 0.1 + 0.02 * torch.arange(n - 60, dtype=torch.float64)  # 0.02 > R apart
    x[:, 60:, 1] = 0.8
    return x


def test_fluid_pairs_drops_kinematic_senders_and_reindexes():
    pos = torch.cat([_clump(2, 70), torch.full((2, 5, 2), 0.501, dtype=torch.float64)], 1)
    s, r = radius_graph(pos, 0.015, n_receivers=70)  # 70 fluid + 5 kinematic nodes per scene
    j, i = fluid_pairs(s, r, 70, 75)
    sb, rb = brute_force_graph(pos[:, :70], 0.015)
    assert edge_set(j, i) == edge_set(sb, rb)  # the fluid-only graph, in fluid indices
    assert len(s) > len(j)  # the kinematic nodes did send edges


def test_density_limit_bounds_clumps_and_leaves_the_rest_alone():
    radius, limit = 0.015, 20.0
    x = _clump()
    pairs = fluid_pairs(*radius_graph(x, radius), 80, 80)
    rho0, _ = fluid_density(x, pairs, radius)
    assert rho0.max() > 40  # 60 particles within 0.006: far above what the water reaches
    y = limit_density(x, pairs, radius, limit, iters=20)
    rho1, _ = fluid_density(y, pairs, radius)
    assert rho1.max() < 0.5 * rho0.max() and rho1.max() < 1.2 * limit
    # corrections are equal and opposite per pair: the centre of mass does not move
    assert torch.allclose(y.mean(1), x.mean(1), atol=1e-12)
    # uncompressed particles (the loose row) are not touched, nor is a state below the bound
    assert torch.equal(y[:, 60:], x[:, 60:])
    assert torch.equal(limit_density(x, pairs, radius, 10 * float(rho0.max()), 3), x)
    # batch equals loop
    one = limit_density(x[1:], fluid_pairs(*radius_graph(x[1:], radius), 80, 80), radius,
                        limit, iters=20)
    assert torch.allclose(y[1:], one, atol=1e-12)
    # differentiable: finite gradients through the projection
    xg = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(limit_density(xg, pairs, radius, limit, 3).square().sum(), xg)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_density_limit_in_the_learned_step_and_its_override(tmp_path):
    task = load_task('contain')
    x = _clump(1, 80)[:, :, None].repeat(1, 1, TINY.history + 1, 1)  # at rest, clumped
    d = torch.as_tensor(task.random_design(1, seed=0))
    kin, kt, segs = scene_geometry(task, d, TINY.kinematic_spacing)
    args = (kin, kt, segs, walls(task), task.sim.tool_radius)
    off = tiny_model().step(x, *args)
    on = tiny_model(cfg=replace(TINY, density_limit=20.0)).step(x, *args)

    def peak(h):
        p = h[:, :, -1]
        return fluid_density(p, fluid_pairs(*radius_graph(p, TINY.radius), 80, 80),
                             TINY.radius)[0].max()

    assert peak(on) < 0.7 * peak(off)
    path = save_weights(tmp_path / 'w.pt', tiny_model(torch.float32))
    assert LearnedSimulator(path, density_limit=12.5).config.density_limit == 12.5
    assert LearnedSimulator(path).config.density_limit == 0.0
    with pytest.raises(ValueError, match='density_limit must be >= 0'):
        LearnedSimulator(path, density_limit=-1.0)
    with pytest.raises(ValueError, match='density_iters must be >= 1'):
        GNSConfig(density_limit=20.0, density_iters=0)


@pytest.mark.parametrize('name', ['contain_shift', 'bimodal'])
def test_shipped_density_bound_never_touches_ground_truth_water(name):
    """The shipped bound acts only on states the real water does not reach."""
    from diffdesign_ros.physics.simulator import GroundTruthSimulator

    cfg = LearnedSimulator().config
    limit, r = cfg.density_limit, cfg.radius
    assert limit > 0
    task = load_task(name)
    frames = GroundTruthSimulator().rollout(task, task.random_design(4, seed=11),
                                            return_frames=True).frames
    x = torch.as_tensor(frames.reshape(-1, *frames.shape[2:]), dtype=torch.float64)
    pairs = fluid_pairs(*radius_graph(x, r), x.shape[1], x.shape[1])
    rho, _ = fluid_density(x, pairs, r)
    assert rho.max() < limit
    assert torch.equal(limit_density(x, pairs, r, limit, cfg.density_iters), x)


@pytest.mark.parametrize('layer_norm', [True, False])
def test_grown_model_computes_the_same_and_its_new_steps_learn(layer_norm):
    cfg = replace(TINY, layer_norm=layer_norm)
    src = tiny_model(cfg=cfg)
    big = grow(src, replace(cfg, mp_steps=4, density_limit=20.0)).double().eval()
    assert big.cfg.mp_steps == 4 and big.cfg.density_limit == 20.0
    task = load_task('contain')
    d = torch.as_tensor(task.random_design(2, seed=5))
    with torch.no_grad():
        a, _ = rollout_tensor(src, task, d, n_steps=4)
        same = grow(src, replace(cfg, mp_steps=4)).double().eval()
        b, _ = rollout_tensor(same, task, d, n_steps=4)
    assert torch.equal(a, b)  # the extra steps are exactly the identity
    # another training noise changes nothing the model computes (its statistics are copied)
    with torch.no_grad():
        quiet = grow(src, replace(cfg, noise_std=1e-4)).double().eval()
        c, _ = rollout_tensor(quiet, task, d, n_steps=4)
    assert quiet.cfg.noise_std == 1e-4 and torch.equal(a, c)
    assert torch.equal(quiet.vel_std, src.vel_std.double())
    # ... and not dead: the zeroed node-update gains get gradients at once; the edge-update
    # gains (whose output reaches the loss only through a node update) after one step
    opt = torch.optim.SGD(big.parameters(), lr=1e-2)
    grads = []
    for _ in range(2):
        opt.zero_grad()
        final, _ = rollout_tensor(big, task, d, n_steps=2)
        final.square().sum().backward()
        grads.append([float(b[-1].weight.grad.abs().sum()) for m in (2, 3)
                      for b in (big.edge_out[m], big.node_mlp[m])])
        opt.step()
    assert grads[0][1] > 0 and grads[0][3] > 0  # node updates of steps 2 and 3
    assert all(g > 0 for g in grads[1])
    # the source's own parameters were copied, not shared
    assert big.edge_e[0].weight.data_ptr() != src.edge_e[0].weight.data_ptr()


def test_stacked_growth_copies_the_trained_steps():
    src = tiny_model()
    big = grow(src, replace(TINY, mp_steps=5), init='stack')
    for m in range(2, 5):
        for name in ('edge_e', 'edge_s', 'edge_r', 'edge_out', 'node_mlp'):
            new, old = getattr(big, name)[m], getattr(src, name)[m % 2]
            for a, b in zip(new.state_dict().values(), old.state_dict().values(), strict=True):
                assert torch.equal(a, b) and a.data_ptr() != b.data_ptr()
    with pytest.raises(ValueError, match='grow init'):
        grow(src, replace(TINY, mp_steps=3), init='zeros')


def test_grow_refuses_other_architectures():
    src = tiny_model()
    for bad in (replace(TINY, mp_steps=1), replace(TINY, mp_steps=3, latent=16),
                replace(TINY, radius=0.03)):
        with pytest.raises(ValueError, match='cannot grow'):
            grow(src, bad)


_FAULTS = '''
import resource, sys
import torch
from diffdesign_ros.malloc import retain_freed_memory
applied = retain_freed_memory() if sys.argv[1] == 'on' else None


def step():  # a learned step in small: 8 tensors of 4 MiB alive together, then all freed
    xs = [torch.ones(1 << 20) for _ in range(8)]
    del xs


def faults(steps):  # minor page faults of ``steps`` steps
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(steps):
        step()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


step()  # the first mapping of the memory is not counted
settle = faults(20)  # where the heap lands may still fault some pages in once
print(applied, settle, faults(20))
'''
_GLIBC_AS_IS = (platform.libc_ver()[0] == 'glibc' and 'LD_PRELOAD' not in os.environ
                and not any(k in os.environ for k in OPERATOR_ENV))


@pytest.mark.skipif(not _GLIBC_AS_IS, reason='needs glibc with its default allocator settings')
def test_retained_memory_is_reused_without_page_faults():
    """Retained, a step's freed tensors are reused by the next step instead of faulted in again.

    (With glibc's defaults the same loop faults in every page of every step in most processes,
    163,000 faults, but not in all: where the heap lands decides, so that is not asserted.)
    """
    out = {}
    env = {k: v for k, v in os.environ.items() if k != OPT_OUT_ENV}
    for mode, extra in (('on', {}), ('opt-out', {OPT_OUT_ENV: '0'})):
        res = subprocess.run([sys.executable, '-c', _FAULTS, 'on'], capture_output=True,
                             text=True, check=True, env={**env, **extra})
        applied, settle, steady = res.stdout.split()
        out[mode] = (applied, int(settle), int(steady))
    assert out['on'][0] == 'True'
    # 20 steps touch 20 x 8192 pages. Retained, the first 20 may still fault a step's worth or
    # a little more (8192-9216 seen on a loaded machine); after them the memory is reused, and
    # the next 20 fault less than one step's pages
    assert out['on'][2] < (32 << 20) // 4096, out
    assert out['opt-out'][0] == 'False'  # DIFFDESIGN_RETAIN_MEMORY=0 leaves glibc alone
    for bad in ({'trim_mb': 0}, {'mmap_mb': 4096}):
        with pytest.raises(ValueError, match='MiB'):
            retain_freed_memory(**bad)
