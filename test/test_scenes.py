"""The chain16 scene families, their features, scene campaigns and the scene-conditioned prior."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from diffdesign_ros.bags import read_run
from diffdesign_ros.bags.dataset import Dataset
from diffdesign_ros.diffusion.normalize import DesignScaler
from diffdesign_ros.physics.definitions import (
    definition_dict,
    task_from_definition,
    task_to_definition,
)
from diffdesign_ros.physics.scenes import (
    CHAIN16,
    CHAIN16_SHIFT,
    FEATURES,
    draw_scenes,
    scene_features,
    scene_from_features,
)
from diffdesign_ros.physics.tasks import available_tasks, load_task


@pytest.mark.parametrize('fam', [CHAIN16, CHAIN16_SHIFT], ids=lambda f: f.name)
def test_the_generator_only_yields_valid_scenes_with_the_flat_tool_clear(fam):
    shift_bounds = load_task('contain_shift').shift_bounds
    for scene in draw_scenes(300, seed=11, fam=fam):
        assert task_from_definition(task_to_definition(scene)) == scene  # validates
        (fl, fr, fb, ft), = scene.fluid_boxes
        ax, ay = scene.tool.anchor
        assert ay <= fb - fam.drop[0] + 1e-12  # the flat tool starts below the fluid
        assert ax + scene.tool.length <= fam.reach + 1e-12
        assert len(scene.obstacles) <= 2
        for wall in scene.obstacles:  # walls stand on the floor, below the flat tool
            (x0, y0), (x1, y1) = wall.points
            assert x0 == x1 and y0 == 0 and 0 < y1 <= ay - fam.wall_gap + 1e-12
        if fam.shift:  # the design of Contain with shift: 16 angles and the mount's x, y
            assert scene.design_dim == 18 and scene.shift
            assert scene.shift_bounds == shift_bounds
        else:
            assert scene.design_dim == 16 and not scene.shift
    counts = np.bincount([len(s.obstacles) for s in draw_scenes(300, seed=11, fam=fam)],
                         minlength=3)
    assert (counts > 30).all(), counts  # zero, one and two walls all occur


def test_the_same_seed_draws_the_same_scenes_and_another_seed_others():
    a, b = draw_scenes(8, 0), draw_scenes(8, 0)
    assert a == b
    assert not {task_to_definition(s) for s in a} & {task_to_definition(s)
                                                       for s in draw_scenes(8, 4242)}


def _same_scene(a, b) -> bool:
    """Equal definitions up to float rounding (1e-12) of their numbers."""
    def flat(x):
        if isinstance(x, dict):
            return [v for k in sorted(x) for v in flat(x[k])]
        if isinstance(x, (list, tuple)):
            return [v for e in x for v in flat(e)]
        return [x]
    fa, fb = flat(definition_dict(a)), flat(definition_dict(b))
    if len(fa) != len(fb):
        return False
    pairs = list(zip(fa, fb, strict=True))
    num = [(x, y) for x, y in pairs if isinstance(x, float)]
    return (all(x == y for x, y in pairs if not isinstance(x, float))
            and np.allclose(*zip(*num, strict=True), rtol=0, atol=1e-12))


@pytest.mark.parametrize('fam', [CHAIN16, CHAIN16_SHIFT], ids=lambda f: f.name)
def test_the_features_fully_determine_the_scene(fam):
    for scene in draw_scenes(100, seed=3, fam=fam):
        f = scene_features(scene, fam)
        assert f.shape == (len(FEATURES),) and (np.abs(f) <= 1 + 1e-9).all()
        assert _same_scene(scene_from_features(f, scene.name, fam), scene)
    one, two = draw_scenes(2, seed=5, fam=fam)
    assert not np.allclose(scene_features(one, fam), scene_features(two, fam))


def test_contain_and_ramp_are_members_and_the_other_tasks_are_refused_by_name():
    for c in [(0.35, 0.15), (0.65, 0.25), (0.5, 0.2)]:
        f = scene_features(load_task('contain', goal=c))
        assert (np.abs(f) <= 1).all()
    assert scene_features(load_task('ramp'))[5] == pytest.approx(1.0)  # reward x at the edge
    words = {'contain_shift': 'no tool shift', 'obstacle': 'no tool shift',
             'bimodal': 'one fluid box', 'multitool': 'chain tool of 16 segments'}
    for name in set(available_tasks()) - {'contain', 'ramp'}:
        with pytest.raises(ValueError, match=words[name]):
            scene_features(load_task(name))


def test_the_shift_family_holds_contain_with_shift_and_no_scene_of_the_other():
    for c in [(0.35, 0.15), (0.65, 0.25), (0.5, 0.2)]:
        assert (np.abs(scene_features(load_task('contain_shift', goal=c), CHAIN16_SHIFT))
                <= 1).all()
    for name in ('contain', 'ramp'):  # the same scenes without the shift are the other family's
        with pytest.raises(ValueError, match="needs the tool shift within the table's bounds"):
            scene_features(load_task(name), CHAIN16_SHIFT)
    on, off = draw_scenes(4, 7, CHAIN16_SHIFT), draw_scenes(4, 7)
    for a, b in zip(on, off, strict=True):  # one draw, the shift on or off
        np.testing.assert_array_equal(scene_features(a, CHAIN16_SHIFT), scene_features(b))
        with pytest.raises(ValueError, match='no tool shift'):
            scene_features(a)
        with pytest.raises(ValueError, match="needs the tool shift within the table's bounds"):
            scene_features(b, CHAIN16_SHIFT)
    narrow = replace(load_task('contain_shift'), shift_bounds=((-0.1, 0.1), (-0.1, 0.1)))
    with pytest.raises(ValueError, match="shift within the table's bounds"):
        scene_features(narrow, CHAIN16_SHIFT)


def test_a_scene_campaign_records_each_run_with_its_definition(tmp_path):
    from diffdesign_ros.experiments.campaign import CampaignConfig, plan_campaign, run_campaign

    class Stub:
        def energy(self, task, designs):
            return -np.cos(designs).mean(1) * task.tool.length

    shifted = plan_campaign(CampaignConfig(methods=('random',), scenes=2, seed=9,
                                           family='chain16_shift'))
    assert [r.spec.task for r in shifted] == [s.name for s in draw_scenes(2, 9, CHAIN16_SHIFT)]
    assert task_from_definition(shifted[0].spec.definition).shift
    with pytest.raises(ValueError, match='unknown scene family'):
        plan_campaign(CampaignConfig(methods=('random',), scenes=2, family='chain17'))
    cfg = CampaignConfig(methods=('random',), scenes=3, seed=9, budget=8,
                         options={'random': {'batch': 4}})
    plan = plan_campaign(cfg)
    assert [r.spec.task for r in plan] == [s.name for s in draw_scenes(3, 9)]
    summary = run_campaign(cfg, tmp_path, progress=False, simulator=Stub())
    assert summary['ran'] == 3 and summary['failed'] == 0
    for r, scene in zip(plan, draw_scenes(3, 9), strict=True):
        assert read_run(tmp_path / r.run_id).task_object() == scene
    again = run_campaign(cfg, tmp_path, progress=False, simulator=Stub())
    assert again['skipped_complete'] == 3
    # a task of one's own (a definition) runs the same way, seeds moved off 0..n-1
    own = draw_scenes(1, seed=77)[0]
    cfg = CampaignConfig(tasks=(), definitions=(task_to_definition(own),), methods=('random',),
                         seeds_per_goal=2, first_seed=100, budget=4,
                         options={'random': {'batch': 4}})
    plan = plan_campaign(cfg)
    assert [r.spec.seed for r in plan] == [100, 101]
    run_campaign(cfg, tmp_path / 'own', progress=False, simulator=Stub())
    assert read_run(tmp_path / 'own' / plan[1].run_id).task_object() == own


def _two_scene_dataset(n: int = 800) -> tuple[Dataset, list]:
    """Scene A's good designs sit at +0.6 (unit), scene B's at -0.6: the condition decides."""
    a, b = draw_scenes(2, seed=21)
    rng = np.random.default_rng(0)
    sc = DesignScaler.of(a)
    which = (np.arange(n) % 2).astype(np.int64)
    u = np.where(which[:, None] == 0, 0.6, -0.6) + 0.05 * rng.standard_normal((n, 16))
    ds = Dataset(designs=sc.from_unit(u), energies=-np.ones(n), percentiles=rng.random(n),
                 task_index=which, goals=np.full((n, 2), np.nan),
                 run_index=which, iteration=np.zeros(n, np.int64),
                 task_names=[a.name, b.name],
                 runs=[{'bag': 'a', 'run_id': 'a', 'method': 'cmaes'},
                       {'bag': 'b', 'run_id': 'b', 'method': 'cmaes'}],
                 task_definitions=[task_to_definition(a), task_to_definition(b)])
    return ds, [a, b]


def test_a_scene_prior_follows_the_scene_it_is_given(tmp_path, monkeypatch):
    """Trained on two scenes with opposite designs: each scene's samples land on its own."""
    import torch

    from diffdesign_ros.diffusion import prior as prior_mod
    from diffdesign_ros.diffusion.train import PriorTrainConfig, train_prior

    ds, (a, b) = _two_scene_dataset()
    cfg = PriorTrainConfig(steps=800, batch=128, lr=3e-3, hidden=48, layers=2, embed=16,
                           ema=0.98, val_goals=0, val_every=400, family='chain16')
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    prior = train_prior(ds, cfg, tmp_path / 'run', progress=False)
    torch.set_num_threads(threads)
    assert prior.family == 'chain16' and prior.task_names == ['chain16']
    sc = DesignScaler.of(a)
    ua = sc.to_unit(prior.sample(a, 64, seed=1)).mean()
    ub = sc.to_unit(prior.sample(b, 64, seed=1)).mean()
    assert ua > 0.3 and ub < -0.3, (ua, ub)
    # a round on runs of its scenes keeps it a family prior: no per-scene keys (the family's
    # features identify a scene; keys of its training scenes would only grow the file)
    from diffdesign_ros.diffusion.finetune import FinetuneConfig, finetune_prior

    again = finetune_prior(prior, ds, FinetuneConfig(steps=2, batch=16))
    assert again.family == 'chain16' and 'scene_keys' not in again.meta
    prior.meta['scene_keys'] = {a.name: 'written by an older round'}
    assert 'scene_keys' not in finetune_prior(prior, ds, FinetuneConfig(steps=2)).meta
    del prior.meta['scene_keys']
    with pytest.raises(prior_mod.PriorError, match='one fluid box'):
        prior.sample(load_task('bimodal'), 2)
    # the saved file keeps its family; a member without a prior of its own is served by it
    monkeypatch.setattr(prior_mod, 'WEIGHTS_DIR', tmp_path)
    prior.save(tmp_path / 'prior_scene_chain16.pt')
    new = draw_scenes(1, seed=99)[0]
    assert prior_mod.load_prior_for('', new).family == 'chain16'
    # the same scene with the shift on is the other family's: this prior does not serve it
    with pytest.raises(prior_mod.PriorError, match='no scene family it belongs to has one'):
        prior_mod.load_prior_for('', draw_scenes(1, seed=99, fam=CHAIN16_SHIFT)[0])
    with pytest.raises(prior_mod.PriorError, match='train prior'):
        prior_mod.load_prior_for('', load_task('bimodal'))


@pytest.mark.parametrize('fam', [CHAIN16, CHAIN16_SHIFT], ids=lambda f: f.name)
def test_every_family_has_a_shipped_prior_that_serves_its_new_scenes(fam):
    """A scene no campaign drew gets its family's prior and designs within its bounds.

    The designs are of the scene's own design space: 18 numbers with the shift on.
    """
    from diffdesign_ros.diffusion.prior import load_prior_for

    scene = draw_scenes(1, seed=31337, fam=fam)[0]
    prior = load_prior_for('', scene)
    assert prior.family == fam.name
    designs = prior.sample(scene, 8, seed=0)
    assert designs.shape == (8, scene.design_dim)
    assert (designs >= scene.lower - 1e-9).all() and (designs <= scene.upper + 1e-9).all()


def test_the_family_flag_needs_scenes_and_names_the_known_families(tmp_path, capsys):
    from diffdesign_ros.cli import main

    assert main(['dataset', 'generate', '--out', str(tmp_path), '--family',
                 'chain16_shift']) == 2
    assert '--family picks the family of --scenes' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(['dataset', 'generate', '--out', str(tmp_path), '--scenes', '2', '--family', 'x'])
    assert 'chain16_shift' in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing ran
