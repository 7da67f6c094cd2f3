"""The regularizer and the schedules of the paper's loss (docs/METHOD.md, "Loss")."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["UniformLaplacian", "laplacian_weight", "lr_factor"]


class UniformLaplacian:
    """The reference's uniform Laplacian: the mean, over all 3N coordinates, of the squared
    offset of each control vertex from the mean of its one-ring.

    nvdiffmodeling's ``laplace_regularizer_const`` (``src/regularizer.py``, which the reference
    loop calls on the control mesh) computes ``mean((sum_j w_ij (x_j - x_i))^2)`` with
    ``w_ij = 1 / |ring(i)|``: a mean over vertices *and* coordinates, so its weights (30
    decaying to 0.6) were tuned against a third of the per-vertex squared length. Its ring
    is built from each face's outgoing half-edges, which on a closed mesh is the one-ring;
    on an open mesh it misses one neighbour of every boundary vertex, where we take the
    whole one-ring (docs/FIDELITY.md). Built once from the control mesh's faces; loose
    vertices (no neighbours) are left out of the mean.
    """

    def __init__(self, faces: np.ndarray, n_vertices: int, device: torch.device | str = "cpu"):
        pairs = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        edges = np.unique(np.sort(pairs, axis=1), axis=0)
        self.edges = torch.from_numpy(edges).to(device)
        degree = np.bincount(edges.reshape(-1), minlength=n_vertices).astype(np.float64)
        self.inverse_degree = torch.from_numpy(1.0 / np.maximum(degree, 1.0)).to(device)
        # Indices, not a mask: a boolean index would make a GPU wait every iteration.
        self.ring = torch.from_numpy(np.flatnonzero(degree > 0)).to(device)

    def __call__(self, vertices: torch.Tensor) -> torch.Tensor:
        """vertices [n,3] (any units) -> scalar, in those units squared."""
        a, b = self.edges[:, 0], self.edges[:, 1]
        ring_sum = (
            torch.zeros_like(vertices).index_add(0, a, vertices[b]).index_add(0, b, vertices[a])
        )
        ring_mean = ring_sum * self.inverse_degree.to(vertices.dtype)[:, None]
        offset = (vertices - ring_mean).index_select(0, self.ring)
        return offset.square().mean()


def lr_factor(iteration: int, decay: float) -> float:
    """The learning-rate factor 10^(-decay * it)."""
    return 10.0 ** (-decay * iteration)


def laplacian_weight(previous: float, iteration: int, minimum: float, decay: float) -> float:
    """lambda_t = (lambda_{t-1} - min) * 10^(-decay * it) + min."""
    return (previous - minimum) * 10.0 ** (-decay * iteration) + minimum
