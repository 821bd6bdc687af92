"""A trained diffusion prior over designs: weights, their checks, and sampling from it.

A :class:`Prior` bundles the denoiser (EMA weights), the SDE, the design space it was trained
on (dimension and bounds, so that designs are normalised by :class:`.normalize.DesignScaler`),
the tasks it knows, and the range of goals c its training data covered. It samples with
classifier-free guidance (Eq. 10) through the DDIM sampler (Eq. 7). Files are read with
``torch.load(weights_only=True)``; a missing, corrupt or mismatched file is a
:class:`PriorError` (a ValueError) naming the problem. Shipped weights live in
``diffdesign_ros/diffusion/weights/prior_<task>.pt``.
"""

from __future__ import annotations

import os
import threading
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from diffdesign_ros.diffusion.denoiser import Cond, MLPConfig, MLPDenoiser
from diffdesign_ros.diffusion.guidance import classifier_free
from diffdesign_ros.diffusion.normalize import DesignScaler, goal_features
from diffdesign_ros.diffusion.sampling import get_sampler
from diffdesign_ros.diffusion.sde import VPSDE
from diffdesign_ros.physics.tasks import Task

FORMAT = 'diffdesign-prior-v1'
WEIGHTS_DIR = Path(__file__).resolve().parent / 'weights'
#: How far (in normalised goal units) a goal may lie outside the training goals' box.
GOAL_MARGIN = 0.1
#: How far a conditioning percentile may lie above the training data's highest.
PERCENTILE_MARGIN = 0.01


class PriorError(ValueError):
    """A prior file is missing, corrupt, or does not fit the task asked for."""


def default_weights(task_name: str) -> Path:
    """Path of the shipped prior of ``task_name`` (it may not exist)."""
    return WEIGHTS_DIR / f'prior_{task_name}.pt'


#: The one answer to a ``weights`` path outside the allowed folders, whether or not it exists.
OUTSIDE_ALLOWED = ("weights must name a prior file inside the design server's allowed folders "
                   '(the shipped weights, prior_dir, weights_dirs)')


def allowed_weights(weights: str, roots) -> str:
    """Return ``weights`` resolved (symlinks followed) if it lies inside one of ``roots``.

    Nothing is opened: the path is resolved with ``os.path.realpath`` (lstat and readlink
    only). Anything else (another folder, ``..`` out, a symlink out, NUL, text that is no file
    name) raises PriorError with :data:`OUTSIDE_ALLOWED`, the same message whether or not the
    file exists, so a client learns nothing of the host's files.
    """
    try:
        if not isinstance(weights, str) or not weights or len(weights) > 4096:
            raise ValueError(weights)
        os.fsencode(weights)  # a name the file system can hold (no lone surrogates)
        real = os.path.realpath(weights)
        for root in roots:
            base = os.path.realpath(root)
            if os.path.commonpath([real, base]) == base and real != base:
                return real
    except (ValueError, TypeError, OSError):
        pass
    raise PriorError(OUTSIDE_ALLOWED)


def resolve_weights(weights: str, task_name: str) -> str:
    """``weights`` if given, else the shipped prior of the task; PriorError if it is missing."""
    path = Path(weights) if weights else default_weights(task_name)
    if not path.is_file():
        raise PriorError(f'no diffusion prior at {path}' + (
            '' if weights else f' (no shipped prior for task {task_name!r}: train one with '
            '`diffdesign train prior` and pass its path as the "weights" option)'))
    return str(path)


@dataclass
class Prior:
    """A diffusion prior.

    Attributes:
        model: the denoiser (EMA weights, eval mode).
        sde: its VP-SDE.
        task_names: tasks it was trained on (its task embedding's rows).
        lower: design lower bounds ``[D]`` it normalises with.
        upper: design upper bounds ``[D]``.
        goal_low: lowest normalised goal features seen in training ``[2]`` (NaN: no goals).
        goal_high: highest ``[2]``.
        meta: training settings and figures (JSON types).

    """

    model: MLPDenoiser
    sde: VPSDE
    task_names: list[str]
    lower: np.ndarray
    upper: np.ndarray
    goal_low: np.ndarray
    goal_high: np.ndarray
    meta: dict

    @property
    def dim(self) -> int:
        """Design parameters D."""
        return self.model.cfg.dim

    @property
    def scaler(self) -> DesignScaler:
        """The normalisation of designs."""
        return DesignScaler(self.lower, self.upper)

    @property
    def family(self) -> str | None:
        """The scene family of a scene prior (it serves every member), else None."""
        return self.meta.get('family')

    # ------------------------------------------------------------------ checks
    def features(self, task: Task) -> tuple[int, np.ndarray, bool]:
        """``(task index, goal features [G], has goal)`` of ``task``; PriorError if refused.

        A task prior: the task's row and its goal c (:meth:`check_task`). A scene prior: row 0
        and the task's scene features (PriorError for a task outside its family).
        """
        if self.family is None:
            index = self.check_task(task)
            feat, has_goal = goal_features(task)
            return index, feat, has_goal
        from diffdesign_ros.physics.scenes import family_of, scene_features  # noqa: PLC0415

        try:
            feat = scene_features(task, family_of(self.family))
        except ValueError as exc:
            raise PriorError(str(exc)) from None
        self._check_space(task)
        return 0, feat, True

    def _check_space(self, task: Task) -> None:
        """Raise PriorError unless ``task`` has the prior's design size and bounds."""
        if task.design_dim != self.dim:
            raise PriorError(f'the prior makes designs of {self.dim} parameters; task '
                             f'{task.name!r} has {task.design_dim}')
        if not (np.allclose(task.lower, self.lower) and np.allclose(task.upper, self.upper)):
            raise PriorError(f'the design bounds of task {task.name!r} differ from the '
                             "prior's")

    def check_task(self, task: Task) -> int:
        """Return the task's index; PriorError if the prior cannot serve it.

        Refused: a task it was not trained on, another design size or bounds, or a goal c
        outside the training goals' range by more than :data:`GOAL_MARGIN` (normalised). A
        scene prior serves every member of its family (index 0).
        """
        if self.family is not None:
            return self.features(task)[0]
        if task.name not in self.task_names:
            raise PriorError(f'the prior was trained on {", ".join(self.task_names)}, not '
                             f'{task.name!r}')
        known = self.meta.get('scene_keys', {}).get(task.name)
        if known is not None:
            from diffdesign_ros.physics.definitions import scene_key  # noqa: PLC0415

            if scene_key(task) != known:
                raise PriorError(f'the prior learned another scene named {task.name!r} '
                                 f'(scene key {known}, this one {scene_key(task)})')
        self._check_space(task)
        feat, has_goal = goal_features(task)
        if has_goal and np.isfinite(self.goal_low).all():
            lo, hi = self.goal_low - GOAL_MARGIN, self.goal_high + GOAL_MARGIN
            if (feat < lo).any() or (feat > hi).any():
                raise PriorError(f'goal c = {task.goal} is outside the range the prior was '
                                 f'trained on ({self.goal_range_text(task)})')
        return self.task_names.index(task.name)

    def goal_range_text(self, task: Task) -> str:
        """Return the trained goal range in task units, for messages."""
        (xl, xh), (yl, yh) = task.goal_range
        lo = np.array([xl, yl]) + (self.goal_low + 1) / 2 * np.array([xh - xl, yh - yl])
        hi = np.array([xl, yl]) + (self.goal_high + 1) / 2 * np.array([xh - xl, yh - yl])
        return f'x in [{lo[0]:.3f}, {hi[0]:.3f}], y in [{lo[1]:.3f}, {hi[1]:.3f}]'

    # ------------------------------------------------------------------ conditioning
    @property
    def percentile_range(self) -> tuple[float, float]:
        """Lowest and highest cost percentile of the training data.

        A prior trained on the best designs only (a dataset built with a cost cutoff) knows
        only their percentiles; files without the record were trained on every design.
        """
        lo, hi = self.meta.get('percentile_range', (0.0, 1.0))
        return float(lo), float(hi)

    def cond(self, task: Task, percentile: float, n: int) -> Cond:
        """Return the condition of ``n`` samples for ``task`` at ``percentile`` (checked).

        PriorError for a percentile more than :data:`PERCENTILE_MARGIN` above the training
        data's highest (:attr:`percentile_range`, e.g. 0.05 after a 5 % cost cutoff): the
        model was never shown such designs. Lower percentiles are the point of conditioning.
        """
        if not 0 <= percentile <= 1:
            raise ValueError(f'percentile must be in [0, 1], got {percentile}')
        lo, hi = self.percentile_range
        if percentile > hi + PERCENTILE_MARGIN:
            raise PriorError(f'percentile {percentile:g} is outside the cost percentiles the '
                             f'prior was trained on ([{lo:.3g}, {hi:.3g}])')
        index, feat, has_goal = self.features(task)
        return Cond.repeat(index, feat, has_goal, percentile, n)

    @torch.no_grad()
    def sample_unit(self, task: Task, x1: np.ndarray, *, percentile: float = 0.0,
                    cfg_scale: float = 2.0, steps: int = 32,
                    sampler: str = 'ddim') -> np.ndarray:
        """Decode base points ``x1 [n, D]`` to designs in ``[-1, 1]`` units (unclipped).

        ``sampler``: a name of :data:`~.sampling.SAMPLERS`; ``steps``: its model evaluations.
        """
        x1 = np.asarray(x1, np.float64)
        if x1.ndim != 2 or x1.shape[1] != self.dim:
            raise ValueError(f'base points must have shape [n, {self.dim}], got {x1.shape}')
        solve = get_sampler(sampler)
        cond = self.cond(task, percentile, len(x1))
        model = classifier_free(self.model, cfg_scale)
        x = torch.as_tensor(x1, dtype=torch.float32)
        return solve(model, self.sde, x, cond, steps).double().numpy()

    def sample(self, task: Task, n: int, *, percentile: float = 0.0, cfg_scale: float = 2.0,
               steps: int = 32, seed: int = 0, sampler: str = 'ddim') -> np.ndarray:
        """``n`` designs ``[n, D]`` for ``task``, within its bounds (no simulator call)."""
        if isinstance(n, bool) or int(n) != n or not 1 <= int(n) <= 100_000:
            raise ValueError(f'n must be an integer in [1, 100000], got {n!r}')
        x1 = np.random.default_rng(seed).standard_normal((int(n), self.dim))
        u = self.sample_unit(task, x1, percentile=percentile, cfg_scale=cfg_scale, steps=steps,
                             sampler=sampler)
        return self.scaler.from_unit(u)

    # ------------------------------------------------------------------ files
    def state(self) -> dict:
        """Everything :meth:`load` needs, as tensors and plain types (``weights_only`` safe)."""
        cfg = asdict(self.model.cfg)
        if cfg['goal_dim'] == 2:  # files of task priors stay byte for byte what they were
            del cfg['goal_dim']
        return {'format': FORMAT, 'model_config': cfg,
                'sde': asdict(self.sde), 'task_names': list(self.task_names),
                'lower': torch.as_tensor(self.lower), 'upper': torch.as_tensor(self.upper),
                'goal_low': torch.as_tensor(self.goal_low),
                'goal_high': torch.as_tensor(self.goal_high),
                'state_dict': self.model.state_dict(), 'meta': self.meta}

    def save(self, path: str | Path) -> Path:
        """Write the prior atomically (temporary file, fsync, rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + '.tmp')
        with open(tmp, 'wb') as fh:
            torch.save(self.state(), fh)
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(path)
        return path

    @classmethod
    def from_state(cls, blob, where: str = 'prior') -> Prior:
        """Build a prior from :meth:`state`'s dict; PriorError naming what is wrong."""
        if not isinstance(blob, dict) or blob.get('format') != FORMAT:
            raise PriorError(f'{where}: not a diffdesign prior (format '
                             f'{blob.get("format") if isinstance(blob, dict) else None!r})')
        try:
            cfg = MLPConfig(**blob['model_config'])
            sde = VPSDE(**blob['sde'])
            sde.validate()
            model = MLPDenoiser(cfg)
            model.load_state_dict(blob['state_dict'])
            prior = cls(model.eval(), sde, list(blob['task_names']),
                        blob['lower'].double().numpy(), blob['upper'].double().numpy(),
                        blob['goal_low'].double().numpy(), blob['goal_high'].double().numpy(),
                        dict(blob.get('meta', {})))
        except (KeyError, TypeError, RuntimeError, ValueError, AttributeError) as exc:
            raise PriorError(f'{where}: mismatched or incomplete prior ({exc})') from None
        if prior.lower.shape != (cfg.dim,) or len(prior.task_names) != cfg.n_tasks:
            raise PriorError(f'{where}: bounds or task list do not match the model')
        for p in model.parameters():
            p.requires_grad_(False)
        return prior

    @classmethod
    def load(cls, path: str | Path) -> Prior:
        """Read a prior file (``weights_only=True``); PriorError if missing or corrupt."""
        path = Path(path)
        if not path.is_file():
            raise PriorError(f'no diffusion prior at {path}')
        try:
            blob = torch.load(path, map_location='cpu', weights_only=True)
        except Exception as exc:  # noqa: BLE001 - unpickling errors have many types
            raise PriorError(f'{path}: cannot read the prior ({type(exc).__name__}: '
                             f'{str(exc)[:200]})') from None
        return cls.from_state(blob, str(path))


_cache: dict[tuple, Prior] = {}
_lock = threading.Lock()


def load_prior_for(weights: str, task: Task) -> Prior:
    """Return the prior for ``task``: ``weights``, else its task prior, else a family's.

    Without ``weights``: the shipped prior of the task's name, else the shipped scene prior
    of the family the task belongs to (:mod:`diffdesign_ros.physics.scenes`). PriorError
    naming the command that makes one if there is none.
    """
    if weights or default_weights(task.name).is_file():
        return load_prior(weights, task.name)
    from diffdesign_ros.physics.scenes import FAMILIES, scene_features  # noqa: PLC0415

    for fam in FAMILIES.values():
        path = default_weights(f'scene_{fam.name}')
        try:
            scene_features(task, fam)
        except ValueError:
            continue
        if path.is_file():
            return load_prior(str(path), task.name)
    raise PriorError(f'no diffusion prior for task {task.name!r}: no shipped prior of that '
                     'name and no scene family it belongs to has one; record runs of it (e.g. '
                     '`diffdesign dataset generate --scenes` or optimize with cmaes) and train '
                     'one with `diffdesign train prior --bags ... --out FILE`, then pass '
                     'weights=FILE')


def load_prior(weights: str, task_name: str) -> Prior:
    """Return the prior of ``weights`` (default: the task's shipped one), cached.

    The cache key includes the file's size and modification time, so a file replaced on disk
    (a retrained prior written atomically) is read again.
    """
    path = Path(resolve_weights(weights, task_name)).resolve()
    st = path.stat()
    key = (str(path), st.st_mtime_ns, st.st_size)
    with _lock:
        if key not in _cache:
            if len(_cache) >= 8:
                _cache.clear()
            _cache[key] = Prior.load(path)
        return _cache[key]
