"""Standalone entry of a ground-truth study: :mod:`diffdesign_ros.experiments.hidden_state`.

Its docstring tells what it measures; usage: ``.venv/bin/python bench/gt_hidden_state.py --help``.
"""

from diffdesign_ros.experiments.hidden_state import main

if __name__ == '__main__':
    raise SystemExit(main())
