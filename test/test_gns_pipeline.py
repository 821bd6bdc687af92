"""GNS commands end to end on a tiny data set: data -> train (+ resume) -> eval -> weights."""

import json

import numpy as np
import pytest

from diffdesign_ros.cli import main
from diffdesign_ros.learned.dataset import DatasetConfig, generate, load_split
from diffdesign_ros.learned.evaluate import spearman
from diffdesign_ros.learned.simulator import DEFAULT_WEIGHTS, LearnedSimulator


@pytest.fixture(scope='module')
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp('gns_data')
    generate(DatasetConfig(out_dir=str(out), tasks=('contain',), n_random_train=1,
                           n_structured=2, n_heldout=2, batch=4), progress=False)
    return out


def test_data_files_are_compact_and_split(data_dir):
    train = load_split(data_dir, 'contain', 'train')
    held = load_split(data_dir, 'contain', 'heldout')
    assert train.frames.shape == (3, 151, 256, 2)
    assert held.frames.shape[0] == 2
    assert set(train.kinds) >= {'flat', 'random'}
    # held-out designs never appear in the training split
    assert not any(np.allclose(h, t) for h in held.designs for t in train.designs)
    with np.load(data_dir / 'contain_train.npz') as z:
        assert z['frames'].dtype == np.uint16
    with pytest.raises(ValueError, match='diffdesign data gns'):
        load_split(data_dir, 'ramp', 'train')


def test_train_resume_eval(data_dir, tmp_path, capsys):
    weights = tmp_path / 'w.pt'
    common = ['train', 'gns', '--data-dir', str(data_dir), '--run-dir', str(tmp_path / 'run'),
              '--weights', str(weights), '--tasks', 'contain', '--latent', '8',
              '--mp-steps', '1', '--history', '2', '--frame-stride', '30', '--batch', '2',
              '--threads', '1', '--quiet']
    assert main(common + ['--steps', '4']) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])['steps'] == 4
    assert main(common + ['--steps', '7', '--resume', '--pushforward', '0.5',
                          '--density-limit', '20']) == 0
    meta = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert meta['steps'] == 7 and meta['pushforward'] == 0.5
    assert LearnedSimulator(weights).config.density_limit == 20.0  # a constraint may change
    # a resume that runs no further step keeps the loss EMA of the steps before it
    assert main(common + ['--steps', '7', '--resume']) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again['steps'] == 7 and again['loss_ema'] == meta['loss_ema']
    assert np.isfinite(meta['loss_ema'])
    # the architecture may not
    assert main(common + ['--steps', '8', '--resume', '--latent', '16']) == 2
    assert 'another model config' in capsys.readouterr().err
    assert weights.stat().st_size < 1_000_000
    assert main(['eval', 'gns', '--weights', str(weights), '--data-dir', str(data_dir),
                 '--tasks', 'contain', '--n', '2', '--gif-dir', str(tmp_path), '--json',
                 '--threads', '1']) == 0
    res = json.loads(capsys.readouterr().out)
    row = res['tasks'][0]
    for key in ('one_step_mse', 'rollout_pos_err', 'final_pos_err', 'energy_mae', 'spearman',
                'final_chamfer', 'gt_floor_final_pos_err', 'gt_floor_spearman'):
        assert key in row
    assert np.isfinite(row['rollout_pos_err'])
    # the per-design energies are the ones the summary figures were computed from
    e_l, e_t = np.array(row['energies_learned']), np.array(row['energies_true'])
    assert e_l.shape == e_t.shape == (2,)
    assert np.isclose(np.abs(e_l - e_t).mean(), row['energy_mae'])
    assert np.isclose(spearman(e_l, e_t), row['spearman'])
    # a set distance never exceeds the matched (per-particle) distance
    assert 0 <= row['final_chamfer'] <= row['final_pos_err'] + 1e-9
    assert 0 <= row['gt_floor_final_chamfer'] <= row['gt_floor_final_pos_err'] + 1e-9
    assert (tmp_path / 'gns_contain.gif').stat().st_size > 0
    # the same figures on the training split: its one random design, not the structured ones
    assert main(['eval', 'gns', '--weights', str(weights), '--data-dir', str(data_dir),
                 '--tasks', 'contain', '--n', '5', '--floor-eps', '0', '--json', '--split',
                 'train', '--threads', '1']) == 0
    row = json.loads(capsys.readouterr().out)['tasks'][0]
    train = load_split(data_dir, 'contain', 'train')
    assert row['split'] == 'train' and row['designs'] == 1
    assert row['energies_true'] == train.energies[train.kinds == 'random'].tolist()
    # a training split without random designs is an error, not an empty report
    no_random = tmp_path / 'no_random'
    no_random.mkdir()
    with np.load(data_dir / 'contain_train.npz') as z:
        arrays = dict(z)
    arrays['kinds'] = np.full_like(arrays['kinds'], 'flat')
    np.savez(no_random / 'contain_train.npz', **arrays)
    assert main(['eval', 'gns', '--weights', str(weights), '--data-dir', str(no_random),
                 '--tasks', 'contain', '--floor-eps', '0', '--split', 'train']) == 2
    assert 'no random designs' in capsys.readouterr().err


def test_stop_at_stops_on_the_schedule_of_steps(data_dir, tmp_path):
    import torch

    from diffdesign_ros.learned.model import GNSConfig
    from diffdesign_ros.learned.simulator import load_weights
    from diffdesign_ros.learned.train import TrainConfig, train

    def run(name, **kw):
        cfg = TrainConfig(model=GNSConfig(latent=8, mp_steps=1, history=2, frame_stride=30),
                          data_dir=str(data_dir), tasks=('contain',), batch=2, lr=1e-2,
                          run_dir=str(tmp_path / name), weights=str(tmp_path / f'{name}.pt'),
                          **kw)
        return train(cfg, progress=False), load_weights(tmp_path / f'{name}.pt')[0]

    meta, a = run('a', steps=6, stop_at=3)
    assert (meta['steps'], meta['target_steps']) == (3, 6)
    _, again = run('b', steps=6, stop_at=3)
    _, short = run('c', steps=3)  # the same 3 steps on a 3-step schedule: other rates
    for (name, p), q in zip(a.named_parameters(), again.parameters(), strict=True):
        assert torch.equal(p, q), name
    assert any(not torch.equal(p, r) for p, r in zip(a.parameters(), short.parameters(),
                                                      strict=True))
    with pytest.raises(ValueError, match='stop_at must be'):
        run('d', steps=6, stop_at=-1)


def test_init_from_grows_a_trained_model_and_records_where_it_started(data_dir, tmp_path,
                                                                      capsys):
    import torch

    from diffdesign_ros.learned.simulator import load_weights, rollout_tensor
    from diffdesign_ros.physics.tasks import load_task

    def cmd(run, weights, *extra):
        return ['train', 'gns', '--data-dir', str(data_dir), '--run-dir', str(tmp_path / run),
                '--weights', str(tmp_path / weights), '--tasks', 'contain', '--latent', '8',
                '--history', '2', '--frame-stride', '30', '--batch', '2', '--threads', '1',
                '--quiet', *extra]

    assert main(cmd('a', 'a.pt', '--mp-steps', '1', '--steps', '3')) == 0
    capsys.readouterr()
    src = str(tmp_path / 'a.pt')
    # zero steps from the file: the grown model (M 1 -> 3) rolls out exactly as the source
    assert main(cmd('b', 'b.pt', '--mp-steps', '3', '--steps', '0', '--init-from', src)) == 0
    meta = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert meta['init_from'] == src and meta['init_from_steps'] == 3
    assert meta['init_from_mp_steps'] == 1
    (a, _), (b, _) = load_weights(src), load_weights(tmp_path / 'b.pt')
    assert b.cfg.mp_steps == 3
    task = load_task('contain')
    x = torch.as_tensor(task.random_design(2, seed=1), dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(rollout_tensor(a, task, x, n_steps=3)[0],
                           rollout_tensor(b, task, x, n_steps=3)[0])
    assert main(cmd('s', 's.pt', '--mp-steps', '2', '--steps', '0', '--init-from', src,
                    '--grow-init', 'stack')) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])['grow_init'] == 'stack'
    stacked, _ = load_weights(tmp_path / 's.pt')
    assert torch.equal(stacked.node_mlp[1][0].weight, a.node_mlp[0][0].weight)
    # a grid branch added to the file starts as the identity, and then trains
    assert main(cmd('g', 'g.pt', '--mp-steps', '1', '--steps', '0', '--init-from', src,
                    '--grid-res', '8', '--grid-layers', '2', '--grid-channels', '4')) == 0
    capsys.readouterr()
    gridded, _ = load_weights(tmp_path / 'g.pt')
    assert gridded.cfg.grid_res == 8 and gridded.grid is not None
    with torch.no_grad():
        assert torch.equal(rollout_tensor(a, task, x, n_steps=3)[0],
                           rollout_tensor(gridded, task, x, n_steps=3)[0])
    assert main(cmd('g', 'g.pt', '--mp-steps', '1', '--steps', '2', '--resume',
                    '--grid-res', '8', '--grid-layers', '2', '--grid-channels', '4')) == 0
    capsys.readouterr()
    trained, _ = load_weights(tmp_path / 'g.pt')
    assert float(trained.grid.out.weight.abs().sum()) > 0
    # a second grid pass (after the new second message-passing step) also starts as the identity
    assert main(cmd('g2', 'g2.pt', '--mp-steps', '2', '--steps', '0', '--init-from',
                    str(tmp_path / 'g.pt'), '--grid-res', '8', '--grid-layers', '2',
                    '--grid-channels', '4', '--grid-passes', '2')) == 0
    capsys.readouterr()
    passes, _ = load_weights(tmp_path / 'g2.pt')
    assert passes.cfg.grid_passes == 2 and len(passes.grid_more) == 1
    with torch.no_grad():
        assert torch.equal(rollout_tensor(trained, task, x, n_steps=3)[0],
                           rollout_tensor(passes, task, x, n_steps=3)[0])
    # training from there, then resuming the run, keeps the record of its start
    assert main(cmd('c', 'c.pt', '--mp-steps', '2', '--steps', '2', '--init-from', src)) == 0
    capsys.readouterr()
    assert main(cmd('c', 'c.pt', '--mp-steps', '2', '--steps', '4', '--resume')) == 0
    meta = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert meta['steps'] == 4 and meta['init_from'] == src
    # a resume that names --init-from is ambiguous; a model that does not fit is refused
    assert main(cmd('c', 'c.pt', '--mp-steps', '2', '--steps', '6', '--resume',
                    '--init-from', src)) == 2
    assert 'drop --init-from to resume' in capsys.readouterr().err
    assert main(cmd('d', 'd.pt', '--mp-steps', '2', '--latent', '16', '--steps', '1',
                    '--init-from', src)) == 2
    assert 'cannot grow' in capsys.readouterr().err
    assert main(cmd('e', 'e.pt', '--steps', '1', '--init-from', str(tmp_path / 'nope.pt'))) == 2
    assert 'not found' in capsys.readouterr().err


def test_train_keeps_the_state_with_the_best_validation_rollout(data_dir, tmp_path, capsys):
    from diffdesign_ros.learned.simulator import load_weights
    from diffdesign_ros.learned.train import TrainConfig, _prepare_val, rollout_score, train

    val_dir = tmp_path / 'val'
    generate(DatasetConfig(out_dir=str(val_dir), tasks=('contain',), n_random_train=0,
                           n_structured=0, n_heldout=3, seed=99, batch=4), progress=False)
    assert sorted(p.name for p in val_dir.iterdir()) == ['contain_heldout.npz']
    with pytest.raises(ValueError, match='nothing to generate'):
        generate(DatasetConfig(out_dir=str(tmp_path / 'none'), tasks=('contain',),
                               n_random_train=0, n_structured=0, n_heldout=0), progress=False)
    weights = tmp_path / 'w.pt'
    common = ['train', 'gns', '--data-dir', str(data_dir), '--run-dir', str(tmp_path / 'run'),
              '--weights', str(weights), '--tasks', 'contain', '--latent', '8',
              '--mp-steps', '1', '--history', '2', '--frame-stride', '30', '--batch', '2',
              '--threads', '1', '--quiet', '--val-dir', str(val_dir), '--val-every', '2',
              '--val-designs', '2']
    assert main(common + ['--steps', '6', '--lr', '0.05']) == 0
    meta = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    hist = meta['val_history']
    assert [h[0] for h in hist] == [2, 4, 6] and all(np.isfinite(h[1]) for h in hist)
    best = min(hist, key=lambda h: h[1])
    assert (meta['val_best_step'], meta['val_best_score']) == (best[0], best[1])
    assert meta['val_metric'] == 'chamfer'
    # the weights file holds exactly that state: re-scoring it gives the recorded figure
    model, stored = load_weights(weights)
    val = _prepare_val(TrainConfig(data_dir=str(data_dir), val_dir=str(val_dir),
                                   val_designs=2), ['contain'])
    assert rollout_score(model, val) == pytest.approx(best[1], rel=1e-5)
    assert stored['val_best_step'] == best[0]
    # a resumed run continues the history, and the last state competes again
    assert main(common + ['--steps', '8', '--resume']) == 0
    meta2 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [h[0] for h in meta2['val_history']] == [2, 4, 6, 8]
    assert meta2['val_history'][:3] == hist
    assert meta2['val_best_score'] == min(h[1] for h in meta2['val_history'])
    # selection by the energy ranking: 1 - Spearman, in [0, 2]; another validation (metric,
    # designs or set) starts a fresh history
    assert main(common + ['--steps', '10', '--resume', '--val-metric', 'spearman',
                          '--val-every', '5', '--val-designs', '3']) == 0
    meta3 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert meta3['val_metric'] == 'spearman' and [h[0] for h in meta3['val_history']] == [10]
    assert 0 <= meta3['val_best_score'] <= 2
    with pytest.raises(ValueError, match='val_designs >= 3'):
        train(TrainConfig(data_dir=str(data_dir), val_dir=str(val_dir), tasks=('contain',),
                          val_metric='spearman', val_designs=2, run_dir=str(tmp_path / 'r3'),
                          weights=str(tmp_path / 'w3.pt'), steps=1), progress=False)
    # selecting on the evaluation split would bias eval gns: refused
    with pytest.raises(ValueError, match='evaluation set'):
        train(TrainConfig(data_dir=str(data_dir), val_dir=str(data_dir), tasks=('contain',),
                          run_dir=str(tmp_path / 'r2'), weights=str(tmp_path / 'w2.pt'),
                          steps=1), progress=False)


def test_window_metric_measures_error_growth_from_true_states(data_dir, tmp_path, capsys):
    import torch

    from diffdesign_ros.learned.evaluate import one_step_predictions, window_errors
    from diffdesign_ros.learned.simulator import LearnedSimulator, load_weights
    from diffdesign_ros.learned.train import TrainConfig, _prepare_val, rollout_score, train

    val_dir = tmp_path / 'val'
    generate(DatasetConfig(out_dir=str(val_dir), tasks=('contain',), n_random_train=0,
                           n_structured=0, n_heldout=2, seed=97, batch=4), progress=False)
    weights = tmp_path / 'w.pt'
    common = ['train', 'gns', '--data-dir', str(data_dir), '--run-dir', str(tmp_path / 'run'),
              '--weights', str(weights), '--tasks', 'contain', '--latent', '8',
              '--mp-steps', '1', '--history', '2', '--frame-stride', '30', '--batch', '2',
              '--threads', '1', '--quiet', '--val-dir', str(val_dir), '--val-every', '2',
              '--val-designs', '2', '--val-metric', 'window']
    window = ['--val-window-starts', '30', '75', '--val-window-frames', '60']
    assert main(common + window + ['--steps', '4', '--lr', '0.05']) == 0
    meta = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert meta['val_metric'] == 'window' and meta['val_window'] == [[30, 75], 60]
    hist = meta['val_history']
    assert [h[0] for h in hist] == [2, 4] and all(h[1] > 0 for h in hist)
    assert meta['val_best_score'] == min(h[1] for h in hist)
    # the score is the mean error of 2 learned steps from frames 30 and 60 (75 on the grid)
    model, _ = load_weights(weights)
    val = _prepare_val(TrainConfig(data_dir=str(data_dir), val_dir=str(val_dir),
                                   val_designs=2, val_metric='window'), ['contain'])
    task, x, frames, _ = val[0]
    errs = [window_errors(model, task, x, frames, s, 2) for s in (30, 60)]
    assert float(torch.stack(errs).mean()) == pytest.approx(meta['val_best_score'], rel=1e-5)
    assert rollout_score(model, val, 'window', ([30, 60], 2)) == pytest.approx(
        meta['val_best_score'], rel=1e-5)
    # batch equals loop, and the first step is the one-step prediction from the true history
    one = [window_errors(model, task, x[i:i + 1], frames[i:i + 1], 30, 2) for i in range(2)]
    assert torch.allclose(errs[0], (one[0] + one[1]) / 2, atol=1e-7)
    sim = LearnedSimulator(weights)
    for s, pred, true in one_step_predictions(sim, task, x.numpy(), frames.numpy()):
        if s == 1:
            assert float(errs[0][0]) == pytest.approx(
                float((pred - true).norm(dim=-1).mean()), rel=1e-5)
    # another window is another validation: a fresh history on resume
    assert main(common + ['--steps', '6', '--resume']) == 0
    meta2 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert meta2['val_window'] == [[20, 60], 50] and [h[0] for h in meta2['val_history']] == [6]
    # bad windows: a clear error, from the function and from train
    with pytest.raises(ValueError, match='step grid'):
        window_errors(model, task, x, frames, 31, 1)
    with pytest.raises(ValueError, match='end by frame 150'):
        window_errors(model, task, x, frames, 120, 2)
    with pytest.raises(ValueError, match='val_window_frames 150'):
        train(TrainConfig(data_dir=str(data_dir), val_dir=str(val_dir), tasks=('contain',),
                          val_metric='window', val_window_starts=(30,), val_window_frames=150,
                          run_dir=str(tmp_path / 'r2'), weights=str(tmp_path / 'w2.pt'),
                          steps=1), progress=False)
    assert main(common + ['--steps', '1', '--run-dir', str(tmp_path / 'r3'),
                          '--val-window-frames', '10']) == 2
    assert 'val_window_frames 10' in capsys.readouterr().err


def test_weight_average_is_kept_resumed_validated_and_written(data_dir, tmp_path, capsys):
    import torch

    from diffdesign_ros.learned.simulator import load_weights
    from diffdesign_ros.learned.train import TrainConfig, _prepare_val, rollout_score, train

    common = ['train', 'gns', '--data-dir', str(data_dir), '--tasks', 'contain', '--latent',
              '8', '--mp-steps', '1', '--history', '2', '--frame-stride', '30', '--batch', '2',
              '--threads', '1', '--quiet', '--lr', '0.05']

    def run(name, *extra):
        assert main(common + ['--run-dir', str(tmp_path / name), '--weights',
                              str(tmp_path / f'{name}.pt'), *extra]) == 0
        meta = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        ckpt = torch.load(tmp_path / name / 'checkpoint.pt', weights_only=True)
        return meta, ckpt, load_weights(tmp_path / f'{name}.pt')[0].state_dict()

    def close(a, b):
        return all(torch.allclose(a[k], b[k], atol=1e-7) for k in a)

    # without validation the weights file is the average, and the checkpoint keeps both
    meta, ckpt, written = run('avg', '--steps', '5', '--weight-ema', '0.5')
    assert meta['weight_ema'] == 0.5 and ckpt['ema']['n'] == 5
    assert close(written, ckpt['ema']['state_dict'])
    assert not close(written, ckpt['state_dict'])  # the average lags the trained state
    # a decay near 0 averages nothing: the average is the last state (plumbing check)
    _, ckpt0, written0 = run('last', '--steps', '3', '--weight-ema', '1e-12')
    assert close(written0, ckpt0['state_dict'])
    # resume continues the average (its count too)
    _, ckpt, _ = run('avg', '--steps', '7', '--weight-ema', '0.5', '--resume')
    assert ckpt['ema']['n'] == 7
    with pytest.raises(ValueError, match='weight_ema'):
        train(TrainConfig(data_dir=str(data_dir), tasks=('contain',), weight_ema=1.0,
                          run_dir=str(tmp_path / 'bad'), weights=str(tmp_path / 'bad.pt'),
                          steps=1), progress=False)
    # with validation both states are scored at every validation; the best of either is written
    val_dir = tmp_path / 'val'
    generate(DatasetConfig(out_dir=str(val_dir), tasks=('contain',), n_random_train=0,
                           n_structured=0, n_heldout=2, seed=98, batch=4), progress=False)
    meta, _, _ = run('val', '--steps', '6', '--weight-ema', '0.5', '--val-dir', str(val_dir),
                     '--val-every', '2', '--val-designs', '2')
    hist, hist_ema = meta['val_history'], meta['val_history_ema']
    assert [h[0] for h in hist] == [h[0] for h in hist_ema] == [2, 4, 6]
    best = min([(h[1], 'trained', h[0]) for h in hist] + [(h[1], 'ema', h[0]) for h in hist_ema])
    assert (meta['val_best_score'], meta['val_best_source'], meta['val_best_step']) == best
    model, _ = load_weights(tmp_path / 'val.pt')
    val = _prepare_val(TrainConfig(data_dir=str(data_dir), val_dir=str(val_dir),
                                   val_designs=2), ['contain'])
    assert rollout_score(model, val) == pytest.approx(best[0], rel=1e-5)


def test_pushforward_target_takes_the_rolled_state_to_the_true_next_frame(data_dir):
    import torch

    from diffdesign_ros.learned.model import GNS, GNSConfig
    from diffdesign_ros.learned.train import TrainConfig, _prepare, pushforward_batch

    cfg = TrainConfig(model=GNSConfig(latent=8, mp_steps=1, history=2, frame_stride=30),
                      data_dir=str(data_dir), tasks=('contain',))
    t = _prepare(cfg)[0]
    model = GNS(cfg.model)
    gen = torch.Generator().manual_seed(0)
    for _ in range(6):
        hist, kin, segs, n_valid, acc = pushforward_batch(t, model, 3, 3, gen)
        assert hist.shape == (3, 256, 3, 2) and acc.shape == (3, 256, 2)
        assert ((n_valid >= 1) & (n_valid <= 2)).all()
        nxt = hist[:, :, -1] + (hist[:, :, -1] - hist[:, :, -2]) + acc
        # the target lands on a ground-truth frame of the rollout grid
        frames = t.frames[:, ::30]  # [R, S + 1, N, 2]
        d = (frames[:, None] - nxt[None, :, None]).abs().amax((-1, -2))  # [R, B, S + 1]
        assert (d.amin((0, 2)) < 1e-6).all()
        # and the input state is the model's, not the ground truth's
        assert not any(torch.allclose(hist[b, :, -1], frames[r, s])
                       for b in range(3) for r in range(len(frames))
                       for s in range(frames.shape[1]))


def test_rollout_loss_reduces_to_the_one_step_loss_and_trains(data_dir, tmp_path, capsys):
    import torch

    from diffdesign_ros.learned.model import GNS, GNSConfig
    from diffdesign_ros.learned.simulator import walls
    from diffdesign_ros.learned.train import (
        TrainConfig,
        _prepare,
        rollout_batch,
        rollout_loss,
        train,
    )
    from diffdesign_ros.physics.energy import kernel_mmd2

    mcfg = GNSConfig(latent=8, mp_steps=1, history=2, frame_stride=30, project=False)
    cfg = TrainConfig(model=mcfg, data_dir=str(data_dir), tasks=('contain',))
    t = _prepare(cfg)[0]
    torch.manual_seed(0)
    model = GNS(mcfg)
    gen = torch.Generator().manual_seed(1)
    # one step without constraints: exactly the one-step acceleration loss of the same state
    hist, kin, segs, n_valid, future = rollout_batch(t, mcfg, 3, 1, gen)
    acc = future[:, 0] - 2 * hist[:, :, -1] + hist[:, :, -2]
    pred = model(hist, kin, t.kin_type, segs, walls(t.data.task), n_valid)
    one_step = (((acc - model.acc_mean) / model.acc_std - pred) ** 2).mean()
    assert float(rollout_loss(model, t, hist, kin, segs, n_valid, future)) == pytest.approx(
        float(one_step), rel=1e-5)
    # without noise the start and the S targets are consecutive frames of one true rollout
    hist, kin, segs, n_valid, future = rollout_batch(t, mcfg, 4, 3, gen, noise=False)
    frames = t.frames[:, ::30]  # [R, S + 1, N, 2]
    for b in range(4):
        seq = torch.cat([hist[b, None, :, -1], future[b]])  # [4, N, 2]
        assert any(torch.equal(seq, frames[r, s:s + 4]) for r in range(len(frames))
                   for s in range(frames.shape[1] - 3))
    # with a latest start, every rollout starts at or before it (frames 0 or 30 here)
    early, _, _, _, _ = rollout_batch(t, mcfg, 16, 2, gen, noise=False, start_max=45)
    for b in range(16):
        assert any(torch.equal(early[b, :, -1], t.frames[r, s]) for r in range(len(t.frames))
                   for s in (0, 30))
    # the gradient of a 3-step loss reaches the parameters through every step
    loss = rollout_loss(model, t, hist, kin, segs, n_valid, future)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    assert model.decoder[0].weight.grad.abs().sum() > 0
    # the set term adds the weight times the squared MMD of the last (3 < MMD_EVERY) state,
    # with its gradient through that last step only
    args = (kin, t.kin_type, segs, walls(t.data.task), t.data.task.sim.tool_radius)
    with torch.no_grad():
        prev = hist
        for i in range(2):
            prev = model.step(prev, *args, torch.clamp(n_valid + i, max=2))
    model.zero_grad()
    last = model.step(prev, *args, torch.clamp(n_valid + 2, max=2))
    mmd = kernel_mmd2(last[:, :, -1], future[:, -1], t.data.task.sigma).mean()
    mmd.backward()
    expected = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    with_mmd = rollout_loss(model, t, hist, kin, segs, n_valid, future, mmd_weight=7.0)
    assert float(mmd) > 0
    assert float(with_mmd) == pytest.approx(float(loss) + 7.0 * float(mmd), rel=1e-5)
    (with_mmd - rollout_loss(model, t, hist, kin, segs, n_valid, future)).backward()
    for p, g in zip(model.parameters(), expected, strict=True):
        torch.testing.assert_close(p.grad, 7.0 * g, rtol=1e-3, atol=1e-6)
    # end to end, and clear errors for impossible settings
    assert main(['train', 'gns', '--data-dir', str(data_dir), '--tasks', 'contain', '--latent',
                 '8', '--mp-steps', '1', '--history', '2', '--frame-stride', '30', '--batch',
                 '2', '--threads', '1', '--quiet', '--run-dir', str(tmp_path / 'r'),
                 '--weights', str(tmp_path / 'w.pt'), '--steps', '4', '--rollout-loss', '0.5',
                 '--rollout-steps', '3', '--rollout-start-max', '30', '--rollout-mmd',
                 '5']) == 0
    meta = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (meta['rollout_share'], meta['rollout_steps']) == (0.5, 3)
    assert (meta['rollout_start_max'], meta['rollout_mmd']) == (30, 5)
    assert np.isfinite(meta['loss_ema'])
    bad = dict(data_dir=str(data_dir), tasks=('contain',), model=mcfg, steps=1,
               run_dir=str(tmp_path / 'b'), weights=str(tmp_path / 'b.pt'))
    with pytest.raises(ValueError, match='pushforward \\+ rollout_share'):
        train(TrainConfig(**bad, rollout_share=0.6, pushforward=0.6), progress=False)
    with pytest.raises(ValueError, match='rollout_steps must be in'):
        train(TrainConfig(**bad, rollout_share=0.5, rollout_steps=6), progress=False)
    with pytest.raises(ValueError, match='set rollout_share > 0'):
        train(TrainConfig(**bad, rollout_mmd=1.0), progress=False)
    with pytest.raises(ValueError, match='rollout_mmd must be >= 0'):
        train(TrainConfig(**bad, rollout_share=0.5, rollout_steps=2, rollout_mmd=float('nan')),
              progress=False)
    with pytest.raises(ValueError, match='rollout_start_max must be'):
        train(TrainConfig(**bad, rollout_share=0.5, rollout_steps=2, rollout_start_max=-1),
              progress=False)


def test_eval_reports_missing_weights(data_dir, tmp_path, capsys):
    assert main(['eval', 'gns', '--weights', str(tmp_path / 'nope.pt'),
                 '--data-dir', str(data_dir), '--tasks', 'contain']) == 2
    assert 'not found' in capsys.readouterr().err


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason='no shipped weights yet')
def test_shipped_weights_load_and_are_small():
    sim = LearnedSimulator()
    assert DEFAULT_WEIGHTS.stat().st_size <= 10 * 2**20
    assert sim.meta.get('steps', 0) > 0
