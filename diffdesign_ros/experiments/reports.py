"""What the experiments' reports share: writing their figures, formatting paired figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def mean_se(a) -> str:
    """Return ``mean +- standard error`` of the values ``a`` (e.g. paired differences)."""
    a = np.asarray(a, float)
    return f'{a.mean():+.4f} +- {a.std(ddof=1) / np.sqrt(a.size):.4f}'


def save_figure(fig, path: str | Path) -> Path:
    """Lay ``fig`` out, write it as a PNG at 110 dpi to ``path`` (folders made), close it."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
