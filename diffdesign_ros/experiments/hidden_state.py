"""What a surrogate that sees only positions gives up: the ground truth without its hidden state.

The learned simulator's state is a short history of particle positions (GNS). The MLS-MPM
ground truth carries more per particle: its velocity ``v`` at the end of the frame (the
positions show only its means over past frames; the weakly compressible water's pressure waves
cross a cell in about two of the 25 substeps of a frame), the APIC affine velocity matrix ``C``
and the volume ratio ``J``. This script runs the ground truth itself, but after every frame
(from frame 2 on) replaces the parts named by ``--reset`` with what the positions alone show:

* ``v``: the second-order finite difference ``(3 x_t - 4 x_{t-1} + x_{t-2}) / (2 dt)``;
* ``J``: 1 (the fluid at rest).

Everything else (``C`` included) is the exact MPM. A least-squares estimate of ``C`` from the
velocities was tried and is not offered: its noise drives a few particles of some scenes to
NaN within a substep, and the MPM kernel then crashes (docs/decisions/gns-position-state.md).

It reports the Spearman correlation of the final energies with the clean rollout's, the mean
final particle error and the Chamfer distance, per task. The estimators are simple ones: a
learned model may infer the hidden state better from its history, so this measures how much
the hidden state matters; it is not a bound.

``--window START STEPS`` measures the error growth instead: the clean state at frame START is
reset once, or after every frame too (``--every-frame``), and rolled on; the mean particle error
against the clean frames after each frame is printed (compare ``bench/gt_step_noise.py
--window``, :mod:`.step_noise`, where the learned model's error is measured the same way).

Usage: ``.venv/bin/python bench/gt_hidden_state.py [--tasks contain] [--n 64] [--reset vJ]
[--window 60 25 [--every-frame]] [--json]``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from tqdm import tqdm

from diffdesign_ros.experiments.step_noise import ground_truth_scene
from diffdesign_ros.learned.dataset import load_split
from diffdesign_ros.learned.evaluate import chamfer, spearman
from diffdesign_ros.physics.energy import energy
from diffdesign_ros.physics.tasks import available_tasks

PARTS = 'vJ'


def velocity_from_positions(x2: np.ndarray, x1: np.ndarray, x0: np.ndarray,
                            dt: float) -> np.ndarray:
    """Second-order one-sided velocity at ``x0`` from positions ``[..., 2]`` at t-2, t-1, t."""
    return (3 * x0 - 4 * x1 + x2) / (2 * dt)


def _check(reset: str) -> None:
    if not reset or set(reset) - set(PARTS):
        raise ValueError(f'reset must be letters of {PARTS!r}, got {reset!r}')


class _Forgetful:
    """The ground truth of ``designs`` whose state can be reset to what positions show."""

    def __init__(self, task, designs: np.ndarray, reset: str):
        _check(reset)
        self.task, self.reset = task, reset
        self.solver, self.state, self.col = ground_truth_scene(task, designs)
        self.past = [self.state.positions()] * 3  # at rest before the start
        self.frame = 0

    def advance(self) -> np.ndarray:
        """One frame of the exact MPM; returns the positions ``[B, N, 2]``.

        Substep by substep (bit-equal to one call), so that an unstable state raises
        FloatingPointError: the explicit MPM can blow up (J <= 0, then NaN, then a crash in the
        kernel) from a state it did not make itself, e.g. a finite-difference velocity of a
        particle bouncing off a capsule.
        """
        for k in range(self.task.sim.substeps_per_frame):
            self.solver.advance(self.state, self.col, 1)
            if not (self.state.volume_ratios() > 0).all():
                raise FloatingPointError(f'the MPM went unstable (J <= 0) in substep {k + 1} '
                                         f'of frame {self.frame + 1}')
        self.frame += 1
        x = self.state.positions()
        self.past = self.past[1:] + [x]
        return x

    def forget(self) -> None:
        """Replace the state's ``reset`` parts by their estimates from the last positions."""
        s = self.state
        x, v, c, j = s.positions(), s.velocities(), s.affine(), s.volume_ratios()
        if 'v' in self.reset:
            v = velocity_from_positions(*self.past, self.task.sim.frame_dt).astype(np.float32)
        if 'J' in self.reset:
            j = np.ones_like(j)
        self.state = self.solver.state_from_arrays(x, v, c, j)


def forgetful_rollout(task, designs: np.ndarray, reset: str) -> np.ndarray:
    """Return the final positions ``[B, N, 2]``, the state reset after every frame from frame 2.

    (Frame 1 has no two past positions of the motion to difference; it is left exact.)
    """
    sim = _Forgetful(task, designs, reset)
    for f in range(1, task.sim.frames + 1):
        sim.advance()
        if f >= 2:
            sim.forget()
    return sim.state.positions()


def window_errors(task, designs: np.ndarray, frames: np.ndarray, start: int, steps: int,
                  reset: str, every_frame: bool = False) -> np.ndarray:
    """Return the mean particle errors ``[steps]`` after frames ``start + 1 ..``, reset at start.

    The state at frame ``start`` is the clean one, reset once (or after every frame too);
    ``frames`` ``[B, F + 1, N, 2]`` are the clean rollouts of ``designs``.
    """
    if not (2 <= start and steps >= 1 and start + steps <= frames.shape[1] - 1):
        raise ValueError(f'the window {start}..{start + steps} must start at frame >= 2 '
                         f'and end by frame {frames.shape[1] - 1}')
    sim = _Forgetful(task, designs, reset)
    for _ in range(start):
        sim.advance()
    sim.forget()
    err = []
    for i in range(1, steps + 1):
        x = sim.advance()
        if every_frame:
            sim.forget()
        err.append(np.linalg.norm(x - frames[:, start + i], axis=-1).mean())
    return np.array(err)


def main(argv=None) -> int:
    """Run the comparison per task and print a row each (or JSON lines)."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--tasks', nargs='*', help='default: every task with data')
    p.add_argument('--n', type=int, default=64, help='held-out designs per task')
    p.add_argument('--reset', default=PARTS, help='what is re-estimated every frame: letters '
                   'of v (velocity), J (volume ratio)')
    p.add_argument('--window', type=int, nargs=2, metavar=('START', 'STEPS'),
                   help='error growth over STEPS frames after a reset at frame START')
    p.add_argument('--every-frame', action='store_true',
                   help='with --window: reset after every frame of the window too')
    p.add_argument('--data-dir', default='out/gns_data')
    p.add_argument('--json', action='store_true')
    a = p.parse_args(argv)
    try:
        _check(a.reset)
    except ValueError as e:
        p.error(str(e))
    if a.n < 3:
        p.error('--n must be >= 3 (a rank correlation)')
    for name in tqdm(a.tasks or available_tasks(), desc='tasks', disable=a.json):
        d = load_split(a.data_dir, name, 'heldout')
        x = d.designs[:a.n].astype(np.float64)
        row = {'task': name, 'reset': a.reset, 'n': len(x)}
        try:
            if a.window:
                err = window_errors(d.task, x, d.frames[:a.n], *a.window, a.reset,
                                    a.every_frame)
                row.update(start=a.window[0], every_frame=a.every_frame,
                           errors=[float(f'{e:.3g}') for e in err])
            else:
                final, true = forgetful_rollout(d.task, x, a.reset), d.frames[:a.n, -1]
                row.update(spearman=spearman(energy(d.task, final.astype(np.float64)),
                                             d.energies[:a.n]),
                           final_pos_err=float(np.linalg.norm(final - true, axis=-1).mean()),
                           chamfer=float(chamfer(final, true).mean()))
        except ValueError as e:
            p.error(str(e))
        except FloatingPointError as e:
            row['unstable'] = str(e)
        if a.json:
            print(json.dumps(row), flush=True)
        else:
            print(' '.join(f'{k}={v}' for k, v in row.items()), flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
