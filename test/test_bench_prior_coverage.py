"""The prior's coverage of a search's best design (bench/prior_coverage.py)."""

import json
import re

import numpy as np
import pytest
from benchscripts import load

from diffdesign_ros.physics import load_task


@pytest.fixture(scope='module')
def coverage():
    return load('prior_coverage')


def test_distances_are_in_the_unit_cube_over_the_tasks_bounds(coverage):
    task = load_task('contain')
    d = coverage.distances(task, np.stack([task.lower, task.upper]), task.upper)
    assert d == pytest.approx([np.sqrt(task.lower.size), 0.0])


def test_one_line_a_goal_and_a_missing_record_is_named(coverage, tmp_path, capsys):
    task = load_task('contain', goal=(0.5, 0.2))
    (tmp_path / 'runs').mkdir()
    for label, best in (('bo', task.upper), ('diffusion_refine', task.lower)):
        (tmp_path / 'runs' / f'contain-{label}-c00.json').write_text(json.dumps(
            {'settings': {'goal': [0.5, 0.2]}, 'run': {'best_design': best.tolist()}}))
    assert coverage.main([str(tmp_path), '--goals', '0', '--n', '8']) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith('c00 (nearest / median of 8):')
    values = [float(v) for v in re.findall(r'\d+\.\d+', out[0])]
    # nearest and median to bo and to diffusion_refine, for the prior and random designs
    assert len(values) == 8 and all(0 < v <= np.sqrt(task.lower.size) for v in values)
    with pytest.raises(SystemExit) as exc:
        coverage.main([str(tmp_path), '--goals', '1'])
    assert exc.value.code == 2 and 'contain-bo-c01.json' in capsys.readouterr().err
