"""Dataset campaign, dataset building from bags, and replay of a bag over DDS."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffdesign_ros.bags import BagError, BagWriter, read_run
from diffdesign_ros.bags.dataset import Dataset, DatasetFilter, build_dataset, cost_percentiles
from diffdesign_ros.bags.reader import raw_messages
from diffdesign_ros.experiments.campaign import CampaignConfig, plan_campaign, run_campaign

ROOT = Path(__file__).resolve().parents[1]


class StubSimulator:
    """A cheap smooth energy per task and goal (the campaign logic does not need MPM)."""

    def __init__(self, fail_on_call: int | None = None) -> None:
        """Optionally raise on the n-th call (a crash in the middle of a campaign)."""
        self.calls, self.fail_on_call = 0, fail_on_call

    def energy(self, task, designs):
        """Return a quadratic bowl whose centre depends on the goal c."""
        self.calls += 1
        if self.fail_on_call is not None and self.calls == self.fail_on_call:
            raise RuntimeError('simulated crash')
        c = np.asarray(task.goal if task.goal is not None else (0.5, 0.2))
        centre = 0.3 * np.sin(np.arange(designs.shape[1]) + 10 * c[0])
        return ((designs - centre) ** 2).sum(1) - 1.0


CFG = CampaignConfig(tasks=('contain',), methods=('cem', 'random'), goals_per_task=25,
                     budget=32, options={'cem': {'population': 8}, 'random': {'batch': 8}})


def test_plan_is_deterministic_and_in_distribution():
    a, b = plan_campaign(CFG), plan_campaign(CFG)
    assert [r.run_id for r in a] == [r.run_id for r in b] and len(a) == 50
    assert len({r.run_id for r in a}) == 50
    for r in a:
        (xl, xh), (yl, yh) = ((0.35, 0.65), (0.15, 0.25))
        assert xl <= r.spec.goal[0] <= xh and yl <= r.spec.goal[1] <= yh
        assert r.spec.options['init' if r.spec.method == 'cem' else 'batch'] in ('flat', 8)


def test_first_seed_moves_the_run_seeds_and_ids():
    cfg = CampaignConfig(tasks=('ramp',), methods=('cmaes',), seeds_per_goal=3, first_seed=100)
    plan = plan_campaign(cfg)
    assert [r.spec.seed for r in plan] == [100, 101, 102]
    assert [r.run_id for r in plan] == [f'ramp-c000-cmaes-s{s}' for s in (100, 101, 102)]
    with pytest.raises(ValueError, match='first_seed'):
        plan_campaign(CampaignConfig(tasks=('ramp',), first_seed=-1))


def test_goal_box_draws_every_goal_inside_it_and_rejects_a_box_outside_the_range():
    box = ((0.59, 0.65), (0.15, 0.25))
    plan = plan_campaign(CampaignConfig(tasks=('contain',), goals_per_task=40, goal_box=box))
    goals = np.array([r.spec.goal for r in plan])
    assert len(goals) == 40 and len(np.unique(goals, axis=0)) == 40
    assert (goals[:, 0] >= 0.59).all() and (goals[:, 0] <= 0.65).all()
    assert (goals[:, 1] >= 0.15).all() and (goals[:, 1] <= 0.25).all()
    assert goals[:, 0].max() - goals[:, 0].min() > 0.03  # spread over the box, not one point
    with pytest.raises(ValueError, match='not inside the goal range'):
        plan_campaign(CampaignConfig(tasks=('contain',), goal_box=((0.6, 0.7), (0.15, 0.25))))
    nan = float('nan')
    for bad in (((0.6, 0.59), (0.15, 0.25)), ((0.6, nan), (0.15, 0.25)), ((0.6,), (0.1, 0.2)),
                'x'):
        with pytest.raises(ValueError, match='goal_box must be'):
            plan_campaign(CampaignConfig(tasks=('contain',), goal_box=bad))


@pytest.fixture(scope='module')
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp('campaign')
    summary = run_campaign(CFG, out, progress=False, simulator=StubSimulator())
    return out, summary


def test_campaign_of_50_runs_builds_a_dataset_equal_to_its_bags(campaign, tmp_path):
    out, summary = campaign
    assert summary['ran'] == 50 and summary['failed'] == 0
    bags = sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith('.'))
    assert len(bags) == 50
    ds = build_dataset(bags)
    path = ds.save(tmp_path / 'd.npz')
    back = Dataset.load(path)
    # round trip: every number of the dataset is the number in the bag
    rows = 0
    for r, bag in enumerate(back.runs):
        log = read_run(bag['bag'])
        sel = back.run_index == r
        np.testing.assert_array_equal(back.designs[sel], log.designs())
        np.testing.assert_array_equal(back.energies[sel], log.energies())
        np.testing.assert_array_equal(back.goals[sel], np.tile(log.goal, (sel.sum(), 1)))
        assert back.task_names[back.task_index[sel][0]] == log.task == 'contain'
        assert bag['method'] == log.method and bag['run_id'] == log.run_id
        rows += sel.sum()
    assert rows == len(back.energies) == 50 * 32
    # percentile = share of the same (task, c) designs with lower energy, recomputed by hand
    for g in np.unique(back.goals, axis=0)[:5]:
        sel = (back.goals == g).all(1)
        e = back.energies[sel]
        want = np.array([(e < x).mean() for x in e])
        np.testing.assert_allclose(back.percentiles[sel], want)
    # CEM learns in every run: its last population is better on average than its first.
    # (On this stub the flat tool sits near the bowl's centre, so 32 calls from it do not
    # reach the flat tool's own energy; on the ground truth they do.)
    for bag in back.runs:
        if bag['method'] == 'cem':
            log = read_run(bag['bag'])
            first, last = log.iterations[0].energies, log.iterations[-1].energies
            assert last.mean() < first.mean(), (log.run_id, first.mean(), last.mean())


def test_filters_count_what_they_remove(campaign):
    out, _ = campaign
    bags = sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith('.'))
    full = build_dataset(bags)
    half = build_dataset(bags, DatasetFilter(max_percentile=0.5))
    removed = half.summary['removed_by_percentile_cutoff']
    assert removed == full.summary['kept'] - len(half.energies)
    assert (half.percentiles <= 0.5).all() and len(half.energies) < len(full.energies)
    cut = float(np.median(full.energies))
    low = build_dataset(bags, DatasetFilter(max_energy=cut))
    assert (low.energies <= cut).all()
    with pytest.raises(ValueError, match='filtered out'):
        build_dataset(bags, DatasetFilter(tasks='non-matching', target_task='contain'))
    with pytest.raises(ValueError, match='needs a target task'):
        build_dataset(bags, DatasetFilter(tasks='matching'))


def test_matching_and_non_matching_tasks(tmp_path):
    cfg = CampaignConfig(tasks=('contain', 'ramp'), methods=('random',), goals_per_task=2,
                         budget=8, options={'random': {'batch': 4}})
    run_campaign(cfg, tmp_path, progress=False, simulator=StubSimulator())
    bags = sorted(p for p in tmp_path.iterdir() if p.is_dir())
    both = build_dataset(bags)
    match = build_dataset(bags, DatasetFilter(tasks='matching', target_task='contain'))
    other = build_dataset(bags, DatasetFilter(tasks='non-matching', target_task='contain'))
    assert len(match.energies) + len(other.energies) == len(both.energies)
    assert {match.task_names[i] for i in match.task_index} == {'contain'}
    assert {other.task_names[i] for i in other.task_index} == {'ramp'}
    assert np.isnan(other.goals).all() and not np.isnan(match.goals).any()


def test_campaign_resumes_after_a_crash(tmp_path):
    cfg = CampaignConfig(tasks=('contain',), methods=('cem',), goals_per_task=4, budget=32,
                         options={'cem': {'population': 8}})
    with pytest.raises(RuntimeError, match='simulated crash'):
        run_campaign(cfg, tmp_path, progress=False, simulator=StubSimulator(fail_on_call=7))
    # runs 0 (4 calls) complete, run 1 crashed in its 3rd iteration: a partial bag
    partial = read_run(tmp_path / 'contain-c001-cem-s0')
    assert not partial.complete and len(partial.iterations) == 2
    with pytest.raises(BagError, match='no recorded result'):
        build_dataset([tmp_path / 'contain-c000-cem-s0', tmp_path / 'contain-c001-cem-s0'])
    ds = build_dataset([tmp_path / 'contain-c001-cem-s0'],
                       DatasetFilter(allow_incomplete=True))
    assert len(ds.energies) == 16 and ds.summary['incomplete_runs'] == 1
    summary = run_campaign(cfg, tmp_path, progress=False, simulator=StubSimulator())
    assert (summary['skipped_complete'], summary['moved_partial'], summary['ran']) == (1, 1, 3)
    assert all(read_run(tmp_path / r.run_id).complete for r in plan_campaign(cfg))
    assert len(list((tmp_path / '.partial').iterdir())) == 1  # kept, not deleted


def test_a_complete_bag_of_another_budget_is_an_error_not_reused(tmp_path):
    cfg = CampaignConfig(tasks=('contain',), methods=('random',), goals_per_task=1, budget=16,
                         options={'random': {'batch': 8}})
    run_campaign(cfg, tmp_path, progress=False, simulator=StubSimulator())
    for other, what in (({'budget': 32}, 'budget'), ({'options': {'random': {'batch': 4}}},
                        'options'), ({'seed': 1}, 'goal'), ({'backend': 'learned'}, 'backend')):
        sim = StubSimulator()
        with pytest.raises(ValueError, match=f'another {what}'):
            run_campaign(dataclasses.replace(cfg, **other), tmp_path, progress=False,
                         simulator=sim)
        assert sim.calls == 0
    again = run_campaign(cfg, tmp_path, progress=False, simulator=StubSimulator())
    assert (again['skipped_complete'], again['ran']) == (1, 0)


def test_campaign_skips_runs_another_process_has_claimed(tmp_path):
    import os
    import socket

    from diffdesign_ros.experiments.claims import claim, claim_path

    cfg = CampaignConfig(tasks=('contain',), methods=('cem',), goals_per_task=2, budget=16,
                         options={'cem': {'population': 8}})
    with claim(claim_path(tmp_path, 'contain-c001-cem-s0')):  # held by "another process"
        summary = run_campaign(cfg, tmp_path, progress=False, simulator=StubSimulator())
    assert summary['ran'] == 1
    assert summary['busy'] == [f'contain-c001-cem-s0 ({socket.gethostname()} pid {os.getpid()})']
    assert not (tmp_path / 'contain-c001-cem-s0').exists()
    again = run_campaign(cfg, tmp_path, progress=False, simulator=StubSimulator())
    assert (again['skipped_complete'], again['ran'], again['busy']) == (1, 1, [])
    assert sorted(p.name for p in tmp_path.iterdir()) == ['contain-c000-cem-s0',
                                                          'contain-c001-cem-s0']


def test_truncated_and_foreign_bags_are_errors(campaign, tmp_path):
    out, _ = campaign
    import shutil

    bag = tmp_path / 'trunc'
    shutil.copytree(out / 'contain-c000-cem-s0', bag)
    f = next(bag.glob('*.mcap'))
    f.write_bytes(f.read_bytes()[:-100])
    with pytest.raises(BagError, match='trunc: unreadable bag'):
        build_dataset([out / 'contain-c001-cem-s0', bag])
    with BagWriter(tmp_path / 'foreign') as w:
        w.add_topic('/chatter', 'std_msgs/msg/String')
        w.write('/chatter', {'data': 'hi'})
    with pytest.raises(BagError, match='not a diffdesign run'):
        build_dataset([tmp_path / 'foreign'])


def test_percentiles_of_ties_and_groups():
    e = np.array([3.0, 1.0, 2.0, 1.0, 5.0])
    g = np.array(['a', 'a', 'a', 'a', 'b'])
    np.testing.assert_array_equal(cost_percentiles(e, g), [0.75, 0.0, 0.5, 0.0, 0.0])


def replay_to_listener(bag: Path, topics: dict, count: int, rate: float, tmp_path: Path):
    """``diffdesign replay bag --rate rate`` to a listener child; the listener's result."""
    from rosutil import dds_env, run_domain

    env = dds_env(tmp_path, run_domain(3))
    err = open(tmp_path / 'listener.err', 'w')  # noqa: SIM115
    listener = subprocess.Popen([sys.executable, str(ROOT / 'test' / 'ros_child.py'), 'listen'],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err,
                                text=True, env=env, cwd=ROOT)
    listener.stdin.write(json.dumps({'topics': topics, 'count': count}))
    listener.stdin.close()
    assert listener.stdout.readline().strip() == 'LISTENING'
    replay = subprocess.run([sys.executable, '-m', 'diffdesign_ros.cli', 'replay', str(bag),
                             '--rate', str(rate), '--wait-subscribers', '1', '--quiet'],
                            env=env, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert replay.returncode == 0, replay.stderr[-4000:]
    assert json.loads(replay.stdout.strip().splitlines()[-1])['messages'] == count
    rest = listener.stdout.read()
    code = listener.wait(timeout=180)
    err.close()
    assert code == 0, (tmp_path / 'listener.err').read_text()[-4000:]
    return json.loads(rest.strip().splitlines()[-1][len('__RESULT__ '):])


def test_replay_delivers_every_message_of_the_bag(campaign, install_prefix, tmp_path):
    """A node subscribed to the replayed topics receives every message, byte for byte."""
    out, _ = campaign
    bag = out / 'contain-c000-cem-s0'
    msgs = list(raw_messages(bag))
    topics = {t: m for t, m, _, _ in msgs}
    out = replay_to_listener(bag, topics, len(msgs), 20, tmp_path)
    got = out['received']
    # counted against metadata.yaml (rosbag2's own count), not the reader replay uses
    import yaml

    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in meta['topics_with_message_count']}
    assert sum(counts.values()) == meta['message_count'] == len(msgs)
    assert {t: len(v) for t, v in got.items()} == counts
    for topic in topics:
        want = [raw for t, _, _, raw in msgs if t == topic]
        have = [bytes.fromhex(h) for h in got[topic]]
        assert len(have) == len(want), topic
        for a, b in zip(have, want, strict=True):
            # DDS pads the serialized payload to a multiple of 4 bytes with zeros
            assert a[:len(b)] == b and set(a[len(b):]) <= {0} and len(a) - len(b) < 4, topic


def test_replay_keeps_the_recorded_spacing_divided_by_rate(install_prefix, tmp_path):
    """Messages 1, 1, 2, 4 s apart, replayed at --rate 4: gaps 0.25, 0.25, 0.5, 1 s.

    Checked by ratios of the gaps (a loaded machine shifts every arrival alike), and the
    whole span against the bag's 8 s within wide bounds (2 s wanted, 8 s without the rate).
    """
    from diffdesign_ros.bags.recorder import TASK_TYPE

    bag = tmp_path / 'spaced'
    stamps = [0.0, 1.0, 2.0, 4.0, 8.0]
    with BagWriter(bag) as w:
        w.add_topic('/spaced', TASK_TYPE)
        for k, t in enumerate(stamps):
            w.write('/spaced', {'name': f'm{k}', 'goal': [], 'backend': ''}, int(t * 1e9))
    out = replay_to_listener(bag, {'/spaced': TASK_TYPE}, 5, 4, tmp_path)
    want_raw = [raw for _, _, _, raw in raw_messages(bag, require_run=False)]
    have = [bytes.fromhex(h) for h in out['received']['/spaced']]
    assert len(have) == 5 and all(a.startswith(b) for a, b in zip(have, want_raw, strict=True))
    gaps = np.diff(out['arrival_seconds']['/spaced'])
    want = np.diff(stamps) / 4
    ratio = gaps / gaps.sum() / (want / want.sum())  # each gap's share of the span
    assert np.all((ratio > 0.5) & (ratio < 2.0)), (gaps, want)
    assert gaps[-1] > 2 * gaps[0], gaps  # 1 s against 0.25 s
    # and the speed: 8 s of bag in 2 s. Due times are absolute, so a slow machine delays an
    # arrival without delaying the ones after it; a replay that ignored --rate takes 8 s.
    assert 1.0 < gaps.sum() < 4.8, gaps


def test_gradient_methods_need_a_differentiable_backend(tmp_path):
    cfg = CampaignConfig(tasks=('contain',), methods=('cem', 'adam'), goals_per_task=1,
                         budget=8)
    with pytest.raises(ValueError, match='adam need gradients'):
        run_campaign(cfg, tmp_path, progress=False, simulator=StubSimulator())
    assert list(tmp_path.iterdir()) == []  # refused before any bag was made
