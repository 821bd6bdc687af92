"""The scene-prior scripts' table of paired gaps (bench/paired_gaps.py)."""

import json
from pathlib import Path

import pytest
from benchscripts import load


@pytest.fixture(scope='module')
def gaps():
    return load('paired_gaps')


def _record(path: Path, bests: dict) -> Path:
    """Write a paired_bags record: scene -> {'diffusion_ps@16': a, 'cmaes@64': b}."""
    path.write_text(json.dumps({'pairs': [], 'runs': {
        s: {'diffusion_ps@16': a, 'cmaes@64': b} for s, (a, b) in bests.items()}}))
    return path


def test_columns_merge_records_and_a_diff_pairs_them_by_scene(gaps, tmp_path, capsys):
    old = [_record(tmp_path / 'o1.json', {'s0': (-0.1, 0.0), 's1': (-0.3, -0.1)}),
           _record(tmp_path / 'o2.json', {'s2': (0.2, 0.0)})]
    new = _record(tmp_path / 'n.json', {'s2': (0.0, 0.0), 's0': (-0.2, 0.0),
                                        's1': (-0.2, -0.1)})
    rc = gaps.main(['--title', 't', '--pair', 'diffusion_ps@16:cmaes@64',
                    '--column', f'old={old[0]},{old[1]}', '--column', f'new={new}',
                    '--diff', 'new - old=new:old'])
    assert rc == 0
    head, rule, row = capsys.readouterr().out.splitlines()
    assert head == '| t | old | new | new - old |' and rule.count('---:') == 3
    # old gaps (-0.1, -0.2, +0.2), new (-0.2, -0.1, 0.0): new - old by scene (-0.1, +0.1, -0.2)
    cells = row.split(' | ')
    assert cells[0] == '| diffusion_ps@16 - cmaes@64'
    assert cells[1].startswith('-0.033 ') and cells[1].endswith('(2/3)')
    assert cells[2].startswith('-0.100 ') and cells[2].endswith('(3/3)')
    assert cells[3].startswith('-0.067 +- 0.088 (2/3)')


def test_records_that_cannot_be_paired_are_refused(gaps, tmp_path, capsys):
    a = _record(tmp_path / 'a.json', {'s0': (-0.1, 0.0), 's1': (-0.3, -0.1)})
    b = _record(tmp_path / 'b.json', {'s0': (-0.2, 0.0)})
    common = ['--title', 't', '--pair', 'diffusion_ps@16:cmaes@64']
    assert gaps.main(common + ['--column', f'a={a}', '--column', f'b={b}',
                               '--diff', 'd=a:b']) == 2
    assert 'different scenes' in capsys.readouterr().err
    assert gaps.main(common + ['--column', f'a={a},{a}']) == 2
    assert 'in two records' in capsys.readouterr().err
    assert gaps.main(['--title', 't', '--pair', 'diffusion_ps@64:cmaes@256',
                      '--column', f'a={a}']) == 2
    assert "scene 's0' has no 'diffusion_ps@64'" in capsys.readouterr().err
    (tmp_path / 'other.json').write_text(json.dumps({'runs': [1, 2]}))
    assert gaps.main(common + ['--column', f'a={tmp_path / "other.json"}']) == 2
    assert 'other.json: not a record of bench/paired_bags.py' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        gaps.main(common + ['--column', f'a={tmp_path / "absent.json"}'])
    assert 'no record at' in capsys.readouterr().err
