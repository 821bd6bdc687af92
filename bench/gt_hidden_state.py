"""What a surrogate that sees only positions gives up: the ground truth without its hidden state.

The learned simulator's state is a short history of particle positions (GNS). The MLS-MPM
ground truth carries more per particle: its velocity ``v`` at the end of the frame (the
positions show only its means over past frames), the APIC affine velocity matrix ``C`` and
the volume ratio ``J``. This script runs the ground truth itself, but after every frame
(from frame 2 on) replaces the parts named by ``--reset`` with what the positions alone show:

* ``v``: the second-order finite difference ``(3 x_t - 4 x_{t-1} + x_{t-2}) / (2 dt)``;
* ``C``: the weighted least-squares velocity gradient of the particle velocities over the
  neighbours within ``h`` (for an affine velocity field it is the field's gradient, which is
  what APIC's ``C`` is then);
* ``J``: 1 (the fluid at rest).

Everything else is the exact MPM. It reports the Spearman correlation of the final energies
with the clean rollout's, the mean final particle error and the Chamfer distance, per task.
The estimators are simple ones: a learned model may infer the hidden state better from its
history, so this is a measure of how much the hidden state matters, not a bound.

``--window START STEPS`` measures the error growth instead: the clean state at frame START is
reset once, or at every frame (``--every-frame``), and rolled on; the mean particle error
against the clean frames after each frame is printed (compare ``bench/gt_step_noise.py
--window``, where the learned model's error is measured the same way).

Usage: ``.venv/bin/python bench/gt_hidden_state.py [--tasks contain] [--n 64] [--reset vCJ]
[--h 0.03125] [--window 60 25 [--every-frame]] [--json]``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from tqdm import tqdm

from diffdesign_ros.learned.dataset import load_split
from diffdesign_ros.learned.evaluate import chamfer, spearman
from diffdesign_ros.physics.energy import energy
from diffdesign_ros.physics.kinematics import collider_segments
from diffdesign_ros.physics.mpm_taichi import TaichiMPMSolver
from diffdesign_ros.physics.tasks import available_tasks

PARTS = 'vCJ'


def velocity_from_positions(x2: np.ndarray, x1: np.ndarray, x0: np.ndarray,
                            dt: float) -> np.ndarray:
    """Second-order one-sided velocity at ``x0`` from positions ``[..., 2]`` at t-2, t-1, t."""
    return (3 * x0 - 4 * x1 + x2) / (2 * dt)


def velocity_gradient(x: np.ndarray, v: np.ndarray, h: float,
                      ridge: float = 1e-3) -> np.ndarray:
    """Weighted least-squares gradient ``[B, N, 2, 2]`` (``[a, b] = dv_a / dx_b``).

    ``x``, ``v`` ``[B, N, 2]``; neighbours within ``h`` weigh ``(1 - d^2 / h^2)^2``. The
    normal matrix gets ``ridge * h^2 * sum(w)`` on its diagonal (about 1 % of a full
    neighbourhood's, so an isolated or collinear particle gets a small gradient instead of a
    huge one; for a full neighbourhood the shrinkage is about 1 %).
    """
    r = x[:, None, :, :] - x[:, :, None, :]  # [B, N (p), N (j), 2]: x_j - x_p
    dv = v[:, None, :, :] - v[:, :, None, :]
    w = np.clip(1.0 - (r ** 2).sum(-1) / h ** 2, 0.0, None) ** 2
    a = np.einsum('bpj,bpja,bpjc->bpac', w, r, r)
    a = a + (ridge * h ** 2 * w.sum(-1))[..., None, None] * np.eye(2)
    return np.einsum('bpj,bpja,bpjc->bpac', w, dv, r) @ np.linalg.inv(a)


def _check(reset: str, h: float) -> None:
    if not reset or set(reset) - set(PARTS):
        raise ValueError(f'reset must be letters of {PARTS!r}, got {reset!r}')
    if not h > 0:
        raise ValueError(f'h must be > 0, got {h}')


class _Forgetful:
    """The ground truth of ``designs`` whose state can be reset to what positions show."""

    def __init__(self, task, designs: np.ndarray, reset: str, h: float):
        _check(reset, h)
        self.task, self.reset, self.h = task, reset, h
        pos0 = task.initial_positions()
        self.solver = TaichiMPMSolver(task.sim, designs.shape[0], pos0.shape[0],
                                      task.particle_volume())
        self.state = self.solver.init_state(pos0)
        self.col = self.solver.colliders(collider_segments(task, designs))
        self.past = [self.state.positions()] * 3  # at rest before the start

    def advance(self) -> np.ndarray:
        """One frame of the exact MPM; returns the positions ``[B, N, 2]``."""
        self.solver.advance(self.state, self.col, self.task.sim.substeps_per_frame)
        x = self.state.positions()
        self.past = self.past[1:] + [x]
        return x

    def forget(self) -> None:
        """Replace the state's ``reset`` parts by their estimates from the last positions."""
        s = self.state
        x, v, c, j = s.positions(), s.velocities(), s.affine(), s.volume_ratios()
        if 'v' in self.reset:
            v = velocity_from_positions(*self.past, self.task.sim.frame_dt).astype(np.float32)
        if 'C' in self.reset:
            c = velocity_gradient(x.astype(np.float64), v.astype(np.float64),
                                  self.h).astype(np.float32)
        if 'J' in self.reset:
            j = np.ones_like(j)
        self.state = self.solver.state_from_arrays(x, v, c, j)


def forgetful_rollout(task, designs: np.ndarray, reset: str, h: float) -> np.ndarray:
    """Return the final positions ``[B, N, 2]``, the state reset after every frame from frame 2.

    (Frame 1 has no two past positions of the motion to difference; it is left exact.)
    """
    sim = _Forgetful(task, designs, reset, h)
    for f in range(1, task.sim.frames + 1):
        sim.advance()
        if f >= 2:
            sim.forget()
    return sim.state.positions()


def window_errors(task, designs: np.ndarray, frames: np.ndarray, start: int, steps: int,
                  reset: str, h: float, every_frame: bool = False) -> np.ndarray:
    """Return the mean particle errors ``[steps]`` after frames ``start + 1 ..``, reset at start.

    The state at frame ``start`` is the clean one, reset once (or after every frame too);
    ``frames`` ``[B, F + 1, N, 2]`` are the clean rollouts of ``designs``.
    """
    if not (2 <= start and steps >= 1 and start + steps <= frames.shape[1] - 1):
        raise ValueError(f'the window {start}..{start + steps} must start at frame >= 2 '
                         f'and end by frame {frames.shape[1] - 1}')
    sim = _Forgetful(task, designs, reset, h)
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
                   'of v (velocity), C (APIC matrix), J (volume ratio)')
    p.add_argument('--h', type=float, default=2 / 64,
                   help='neighbourhood radius of the C estimate (default 2 grid cells)')
    p.add_argument('--window', type=int, nargs=2, metavar=('START', 'STEPS'),
                   help='error growth over STEPS frames after a reset at frame START')
    p.add_argument('--every-frame', action='store_true',
                   help='with --window: reset after every frame of the window too')
    p.add_argument('--data-dir', default='out/gns_data')
    p.add_argument('--json', action='store_true')
    a = p.parse_args(argv)
    try:
        _check(a.reset, a.h)
    except ValueError as e:
        p.error(str(e))
    if a.n < 3:
        p.error('--n must be >= 3 (a rank correlation)')
    for name in tqdm(a.tasks or available_tasks(), desc='tasks', disable=a.json):
        d = load_split(a.data_dir, name, 'heldout')
        x = d.designs[:a.n].astype(np.float64)
        row = {'task': name, 'reset': a.reset, 'h': a.h, 'n': len(x)}
        if a.window:
            try:
                err = window_errors(d.task, x, d.frames[:a.n], *a.window, a.reset, a.h,
                                    a.every_frame)
            except ValueError as e:
                p.error(str(e))
            row.update(start=a.window[0], every_frame=a.every_frame,
                       errors=[float(f'{e:.3g}') for e in err])
        else:
            final, true = forgetful_rollout(d.task, x, a.reset, a.h), d.frames[:a.n, -1]
            row.update(spearman=spearman(energy(d.task, final.astype(np.float64)),
                                         d.energies[:a.n]),
                       final_pos_err=float(np.linalg.norm(final - true, axis=-1).mean()),
                       chamfer=float(chamfer(final, true).mean()))
        if a.json:
            print(json.dumps(row), flush=True)
        else:
            print(' '.join(f'{k}={v}' for k, v in row.items()), flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
