"""Standalone entry of a ground-truth study: :mod:`diffdesign_ros.experiments.step_noise`.

Its docstring tells what it measures; usage: ``.venv/bin/python bench/gt_step_noise.py --help``.
"""

from diffdesign_ros.experiments.step_noise import main

if __name__ == '__main__':
    raise SystemExit(main())
