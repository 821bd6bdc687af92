"""Plots straight from bags: best energy against simulator calls, one line a run."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def best_curve(log) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(calls [K], best energy so far [K])`` after each recorded iteration."""
    calls = np.cumsum([it.simulator_calls for it in log.iterations])
    best = np.minimum.accumulate([float(it.energies.min()) for it in log.iterations])
    return calls, best


def run_label(log) -> str:
    """Return ``method, budget B (task, c, seed)``: what tells runs apart in a legend."""
    goal = f' c=({", ".join(f"{g:.3g}" for g in log.goal)})' if log.goal else ''
    return f'{log.method}, budget {log.budget} ({log.task}{goal}, seed {log.seed})'


def plot_runs(logs: list, path: str | Path, title: str = '') -> list[str]:
    """Draw every run's best energy against calls to ``path`` (PNG); return the labels."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    if not logs:
        raise ValueError('no runs to plot')
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    labels = []
    for log in logs:
        if not log.iterations:
            continue
        calls, best = best_curve(log)
        labels.append(run_label(log))
        ax.step(calls, best, where='post', label=labels[-1])
    if not labels:
        plt.close(fig)
        raise ValueError('none of the runs recorded an iteration')
    ax.set_xlabel('simulator calls')
    ax.set_ylabel('best energy so far (lower is better)')
    ax.set_title(title or 'best energy against calls')
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return labels
