"""Neighbour graphs by a cell-list radius query, batched over scenes, in plain torch.

Nodes of scene ``b`` are rows ``b * N .. b * N + N - 1`` of the flattened ``[B * N, 2]``
positions. Every node is hashed to a square cell of side ``radius``; the key
``(scene, cell_y, cell_x)`` is unique per scene, so graphs of different scenes never mix. The
keys are sorted once; each receiver then looks up the 3 x 3 cells around its own by binary
search (``torch.searchsorted``), gathers the nodes of those cells (concatenated ranges, no
padding to the fullest cell) and keeps those within the radius. Cost:
``O(B N log(B N) + R * 9 * mean occupancy)`` for ``R`` receivers.
"""

from __future__ import annotations

import torch

_OFFSETS = ((-1, -1), (0, -1), (1, -1), (-1, 0), (0, 0), (1, 0), (-1, 1), (0, 1), (1, 1))


@torch.no_grad()
def radius_graph(positions: torch.Tensor, radius: float,
                 n_receivers: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Directed edges ``sender -> receiver`` between nodes closer than ``radius``.

    Args:
        positions: node positions ``[B, N, 2]`` (any dtype; no gradient is taken).
        radius: connectivity radius (strict: ``|x_s - x_r| < radius``).
        n_receivers: only the first ``n_receivers`` nodes of each scene receive edges (the
            fluid particles; kinematic nodes come after them and only send). Default: all.

    Returns:
        ``(senders, receivers)``, int64 ``[E]`` each, flat indices into ``B * N``, no self
        edges, sorted by receiver.

    """
    if positions.ndim != 3 or positions.shape[-1] != 2:
        raise ValueError(f'positions must have shape [B, N, 2], got {tuple(positions.shape)}')
    if not radius > 0:
        raise ValueError(f'radius must be > 0, got {radius}')
    b, n, _ = positions.shape
    nr = n if n_receivers is None else int(n_receivers)
    dev = positions.device
    p = positions.reshape(-1, 2).to(torch.float64)
    if p.shape[0] == 0 or nr == 0:
        empty = torch.zeros(0, dtype=torch.long, device=dev)
        return empty, empty
    origin = p.min(0).values
    cell = torch.floor((p - origin) / radius).long() + 1  # 1-cell margin: no wrap-around
    gx = int(cell[:, 0].max()) + 2
    gy = int(cell[:, 1].max()) + 2
    scene = torch.arange(b, device=dev).repeat_interleave(n)
    key = (scene * gy + cell[:, 1]) * gx + cell[:, 0]
    order = torch.argsort(key)
    skey = key[order]
    recv = (torch.arange(b, device=dev)[:, None] * n
            + torch.arange(nr, device=dev)[None]).reshape(-1)
    offs = torch.tensor([dy * gx + dx for dx, dy in _OFFSETS], device=dev)
    query = key[recv][:, None] + offs[None]  # [R, 9]
    start = torch.searchsorted(skey, query).reshape(-1)
    count = torch.searchsorted(skey, query, right=True).reshape(-1) - start  # [R * 9]
    # every (receiver, cell) range of sorted nodes, concatenated without padding: candidate
    # i of range r sits at slot start[r] + (i - first[r]), first[r] = the range's offset
    total = int(count.sum())
    first = torch.cumsum(count, 0) - count
    rng = torch.arange(total, device=dev)
    slot = rng + torch.repeat_interleave(start - first, count, output_size=total)
    cand = order[slot]
    rcv = torch.repeat_interleave(recv.repeat_interleave(9), count, output_size=total)
    d2 = ((p[cand] - p[rcv]) ** 2).sum(-1)
    ok = (d2 < radius * radius) & (cand != rcv)
    return cand[ok], rcv[ok]


def brute_force_graph(positions: torch.Tensor, radius: float,
                      n_receivers: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Return the edges of :func:`radius_graph` by an O(B N^2) search (a test reference)."""
    b, n, _ = positions.shape
    nr = n if n_receivers is None else int(n_receivers)
    p = positions.to(torch.float64)
    d2 = ((p[:, :nr, None] - p[:, None]) ** 2).sum(-1)  # [B, nr, N]
    ok = d2 < radius * radius
    ok[:, torch.arange(nr), torch.arange(nr)] = False
    bi, r, s = ok.nonzero(as_tuple=True)
    return bi * n + s, bi * n + r
