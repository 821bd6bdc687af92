"""Particle sampling of the base distribution (Algorithm 1), as pure functions.

Round k decodes N base points ``x_1`` to designs ``x_0`` (a reverse ODE, :mod:`.sampling`),
adds both to the archives, weights the *whole* archive by ``w ~ exp(-E(x_0) / tau)`` (computed
in log space), draws N base points from the archive by those weights, perturbs them with
``N(0, sigma^2 I)`` and repeats; the best ``x_0`` of the archive is returned. The listing
resamples ``|S_1|`` (N (k + 1)) points at round k while the text counts O(N k) evaluations;
resampling N per round matches the text and is what this does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


def ps_weights(energies: np.ndarray, tau: float) -> np.ndarray:
    """Normalised importance weights ``softmax(-E / tau)`` over the archive, ``[M]``."""
    if not tau > 0:
        raise ValueError(f'tau must be > 0, got {tau}')
    z = -np.asarray(energies, np.float64) / tau
    z = z - z.max()  # log-sum-exp: the largest weight is exp(0)
    w = np.exp(z)
    return w / w.sum()


def ps_resample(base: np.ndarray, energies: np.ndarray, n: int, tau: float, sigma: float,
                rng: np.random.Generator) -> np.ndarray:
    """Draw ``n`` new base points from the archive ``base [M, D]`` with weights, then perturb.

    Returns ``[n, D]``: ``x~ ~ N(x-bar, sigma^2 I)`` with ``x-bar ~ sum_i w_i delta(x_1^i)``.
    """
    if not sigma >= 0:
        raise ValueError(f'sigma must be >= 0, got {sigma}')
    w = ps_weights(energies, tau)
    idx = rng.choice(len(base), size=int(n), p=w)
    return base[idx] + sigma * rng.standard_normal((int(n), base.shape[1]))


@dataclass
class Archive:
    """The archives of Algorithm 1.

    Attributes:
        base: ``S_1``, base points ``[M, D]`` (the denoiser's normalised units).
        designs: ``S_0``, their decoded designs ``[M, D]`` (design units).
        energies: ``E(x_0)`` ``[M]``.

    """

    base: np.ndarray
    designs: np.ndarray
    energies: np.ndarray

    @classmethod
    def empty(cls, dim: int) -> Archive:
        """Return an archive with no entries for designs of ``dim`` parameters."""
        return cls(np.zeros((0, dim)), np.zeros((0, dim)), np.zeros(0))

    def add(self, base: np.ndarray, designs: np.ndarray, energies: np.ndarray) -> Archive:
        """Return the archive with a round's entries appended."""
        return Archive(np.concatenate([self.base, base]), np.concatenate([self.designs, designs]),
                       np.concatenate([self.energies, np.asarray(energies, np.float64)]))

    def best(self) -> tuple[np.ndarray, float]:
        """Return the archive's lowest-energy design ``[D]`` and its energy."""
        i = int(np.argmin(self.energies))
        return self.designs[i], float(self.energies[i])


def particle_sampling(decode: Callable[[np.ndarray], np.ndarray],
                      energy: Callable[[np.ndarray], np.ndarray], n: int, rounds: int, dim: int,
                      tau: float, sigma: float, rng: np.random.Generator) -> Archive:
    """Algorithm 1 in process: ``rounds`` rounds of ``n`` particles; returns the archive.

    ``decode(x_1 [n, D]) -> x_0 [n, D]`` and ``energy(x_0) -> [n]``; ``archive.best()`` is the
    algorithm's output. (The design server runs the same steps through ask/tell, so that every
    evaluation is a budgeted, recorded simulator call.)
    """
    if n < 1 or rounds < 1:
        raise ValueError(f'need n >= 1 particles and rounds >= 1, got {n}, {rounds}')
    archive = Archive.empty(dim)
    x1 = rng.standard_normal((n, dim))
    for k in range(rounds):
        x0 = decode(x1)
        archive = archive.add(x1, x0, energy(x0))
        if k + 1 < rounds:
            x1 = ps_resample(archive.base, archive.energies, n, tau, sigma, rng)
    return archive
