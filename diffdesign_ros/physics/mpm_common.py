"""What the MLS-MPM engines share: the collider constants, the state classes, the set-up.

The forward engines (:mod:`.mpm_warp`, :mod:`.mpm_taichi`, the NumPy reference
:mod:`.mpm_numpy`) and the differentiable one (:mod:`.mpm_diff`) solve one model (see
:mod:`.mpm_warp` for the physics); the numbers every one of them must use alike live here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from diffdesign_ros.physics.tasks import SimConfig

#: Capsule projection sweeps over all segments per substep (resolves concave joints).
COLLIDER_PASSES = 2
#: Density of the water (mass per unit area): a particle's mass is its volume times this.
WATER_DENSITY = 1.0
#: Coordinate of the far-away degenerate segment a scene without colliders gets, so that
#: array shapes stay non-empty.
FAR_SEGMENT = 1.0e3


def host(values) -> np.ndarray:
    """Return a NumPy view of an engine array (a Warp array's ``numpy()``, or the array)."""
    return values.numpy() if hasattr(values, 'numpy') else np.asarray(values)


@dataclass
class MPMState:
    """Particle state of ``B`` scenes of ``N`` particles (engine arrays, updated in place).

    The Warp engine holds Warp arrays (vec2 and mat22 elements), the NumPy reference float32
    NumPy arrays of the shapes below.

    Attributes:
        x: positions ``[B, N, 2]``.
        v: velocities ``[B, N, 2]``.
        C: APIC affine velocity matrices ``[B, N, 2, 2]`` (row, column).
        J: volume ratios ``[B, N]``.

    """

    x: Any
    v: Any
    C: Any
    J: Any

    def positions(self) -> np.ndarray:
        """Copy of the positions as float32 ``[B, N, 2]``."""
        return host(self.x).copy()

    def to_numpy(self) -> MPMState:
        """Return a copy of this state on NumPy arrays (the reference engine's state)."""
        return MPMState(*(host(a).copy() for a in (self.x, self.v, self.C, self.J)))


@dataclass
class Colliders:
    """Static capsule colliders of ``B`` scenes: ``K`` segments each plus a node field.

    Engine arrays as in :class:`MPMState`.

    Attributes:
        seg_a: first end points ``[B, K, 2]``.
        seg_b: second end points ``[B, K, 2]``.
        node_d: distance of every grid node to the nearest segment ``[B, G, G]``.
        node_n: unit normal from the nearest segment to the node ``[B, G, G, 2]`` (zero on a
            segment's centre line).

    """

    seg_a: Any
    seg_b: Any
    node_d: Any
    node_n: Any

    @property
    def n_segments(self) -> int:
        """Number of segment slots per scene (1 far-away placeholder when K = 0)."""
        return self.seg_a.shape[1]


class MPMScenes:
    """The set-up every forward engine starts from: ``batch`` scenes of ``n_particles``.

    Attributes:
        sim: the simulation settings (validated).
        batch: scenes B.
        n_particles: particles N per scene.
        p_vol: volume (area) per particle.
        p_mass: mass per particle (``p_vol * WATER_DENSITY``).
        lo: lower particle bound per axis (``sim.particle_bounds``).
        hi: upper particle bound per axis.
        vmax: particle speed cap (``sim.max_particle_speed``).

    """

    def __init__(self, sim: SimConfig, batch: int, n_particles: int, particle_volume: float):
        """Check and keep the set-up; ValueError for bad settings or sizes."""
        sim.validate()
        if batch < 1 or n_particles < 1:
            raise ValueError(f'need batch >= 1 and n_particles >= 1, got {batch}, {n_particles}')
        self.sim = sim
        self.batch = batch
        self.n_particles = n_particles
        self.p_vol = float(particle_volume)
        self.p_mass = self.p_vol * WATER_DENSITY
        self.lo, self.hi = sim.particle_bounds
        self.vmax = sim.max_particle_speed

    def segment_array(self, segments: np.ndarray) -> np.ndarray:
        """Check segments ``[B, K, 2, 2]`` (K may be 0); float32 ``[B, max(K, 1), 2, 2]``.

        A scene without segments gets one far-away degenerate segment (:data:`FAR_SEGMENT`).
        """
        seg = np.asarray(segments, np.float32)
        if seg.ndim != 4 or seg.shape[0] != self.batch or seg.shape[2:] != (2, 2):
            raise ValueError(f'segments must have shape [{self.batch}, K, 2, 2], '
                             f'got {seg.shape}')
        if seg.shape[1] == 0:
            seg = np.full((self.batch, 1, 2, 2), FAR_SEGMENT, np.float32)
        return seg
