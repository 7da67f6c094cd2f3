"""The Loop limit surface as a fixed, differentiable linear operator on the control vertices."""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
import torch

from .loop import limit_matrix, midpoint_matrix, subdivision_matrix, tangent_matrices
from .topology import MeshError, Topology

__all__ = ["LimitSurface", "SparseOperator"]


class SparseOperator:
    """A fixed sparse matrix A [N,n] applied to dense tensors, differentiable in the tensor.

    The product runs as a CSR matrix product where the device supports one, and otherwise as a
    gather followed by ``index_add`` (the same arithmetic, e.g. on Apple MPS). Its backward
    applies the stored transpose, so double backward works too.
    """

    def __init__(
        self,
        matrix: sp.spmatrix,
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        kernel: str = "auto",
    ) -> None:
        if kernel not in ("auto", "csr", "scatter"):
            raise ValueError(f"kernel must be 'auto', 'csr' or 'scatter', got {kernel!r}")
        matrix = sp.csr_matrix(matrix, dtype=np.float64)
        self.matrix = matrix
        self.shape = matrix.shape
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self._forward = _Kernel(matrix, dtype, self.device, kernel)
        self._transpose = _Kernel(matrix.T.tocsr(), dtype, self.device, kernel)

    @property
    def kernel(self) -> str:
        """'csr' or 'scatter': how the product runs on this device."""
        return self._forward.kind

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> SparseOperator:
        """A copy of this operator on another device and/or in another floating dtype."""
        return SparseOperator(
            self.matrix,
            dtype=dtype or self.dtype,
            device=device if device is not None else self.device,
            kernel=self._forward.requested,
        )

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Apply A to x of shape [n,C] or [B,n,C]; returns [N,C] or [B,N,C]."""
        if x.shape[-2] != self.shape[1]:
            raise ValueError(
                f"expected {self.shape[1]} rows (control vertices), got shape {tuple(x.shape)}"
            )
        if x.dim() == 2:
            return _Apply.apply(x, self._forward, self._transpose)
        if x.dim() != 3:
            raise ValueError(f"expected a [n,C] or [B,n,C] tensor, got shape {tuple(x.shape)}")
        batch, n, channels = x.shape
        flat = x.permute(1, 0, 2).reshape(n, batch * channels)
        out = _Apply.apply(flat, self._forward, self._transpose)
        return out.reshape(-1, batch, channels).permute(1, 0, 2)


class _Kernel:
    """One sparse matrix on one device: CSR where the device multiplies CSR, else COO arrays."""

    def __init__(
        self, matrix: sp.csr_matrix, dtype: torch.dtype, device: torch.device, kind: str
    ) -> None:
        self.requested = kind
        self.rows = matrix.shape[0]
        self.csr = self._csr(matrix, dtype, device) if kind in ("auto", "csr") else None
        if self.csr is None:
            if kind == "csr":
                raise RuntimeError(f"sparse CSR products are not supported on {device}")
            coo = matrix.tocoo()
            self.row_index = torch.from_numpy(coo.row.astype(np.int64)).to(device)
            self.col_index = torch.from_numpy(coo.col.astype(np.int64)).to(device)
            self.values = torch.from_numpy(coo.data).to(device=device, dtype=dtype)
        self.kind = "csr" if self.csr is not None else "scatter"

    @staticmethod
    def _csr(matrix: sp.csr_matrix, dtype: torch.dtype, device: torch.device):
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
                csr = torch.sparse_csr_tensor(
                    torch.from_numpy(matrix.indptr.astype(np.int64)),
                    torch.from_numpy(matrix.indices.astype(np.int64)),
                    torch.from_numpy(matrix.data).to(dtype),
                    size=matrix.shape,
                    check_invariants=False,  # built by scipy, valid by construction
                ).to(device)
                # Probe once: some backends hold sparse tensors but cannot multiply them.
                csr @ torch.zeros(matrix.shape[1], 1, dtype=dtype, device=device)
        except (RuntimeError, NotImplementedError, TypeError):
            return None
        return csr

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.csr is not None:
            return self.csr @ x
        out = x.new_zeros(self.rows, x.shape[1])
        return out.index_add_(0, self.row_index, x[self.col_index] * self.values[:, None])


class _Apply(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, forward: _Kernel, transpose: _Kernel) -> torch.Tensor:
        ctx.kernels = (forward, transpose)
        return forward(x.contiguous())

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        forward, transpose = ctx.kernels
        return _Apply.apply(grad, transpose, forward), None, None


class LimitSurface:
    """Control vertices [n,3] -> points on the Loop limit surface at subdivision level k.

    Level k means: Loop-subdivide the control mesh k times, then move every vertex of the
    result to its limit position. Level 0 is the paper's operator: the control mesh's own
    topology, with its vertices on the limit surface. The operator is built once (numpy/scipy)
    and applied as a sparse matrix product, differentiable in the control vertices.

    Args:
        faces: [F,3] control triangles (quads and n-gons: see ``triangulate``).
        n_vertices: number of control vertices n.
        levels: subdivision level k >= 0.
        uvs: optional [T,2] UV coordinates, face-varying through ``uv_faces``.
        uv_faces: [F,3] indices into ``uvs`` per face corner (required with ``uvs``).
        dtype: floating dtype of the operators.
        device: torch device of the operators (CPU, CUDA or MPS).

    Attributes:
        faces: [F_k,3] int64 faces of the level-k mesh (F_k = 4^k F).
        n_points: N_k, the number of level-k vertices (the first n follow the control vertices).
        uvs, uv_faces: level-k UV points [T_k,2] float32 and their faces [F_k,3], or None.
        matrix: [N_k,n] float64 scipy CSR of the position operator.
    """

    def __init__(
        self,
        faces: np.ndarray,
        n_vertices: int,
        levels: int = 0,
        *,
        uvs: np.ndarray | None = None,
        uv_faces: np.ndarray | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        if not isinstance(levels, (int, np.integer)) or levels < 0:
            raise ValueError(f"levels must be an integer >= 0, got {levels!r}")
        topology = Topology.from_faces(faces, n_vertices)
        refine = sp.identity(n_vertices, format="csr")
        uv_refine, uv_level_faces = _check_uvs(uvs, uv_faces, len(topology.faces))
        for _ in range(levels):
            step, next_faces = subdivision_matrix(topology)
            refine = step @ refine
            topology = Topology.from_faces(next_faces, step.shape[0])
            if uv_refine is not None:
                uv_step, uv_level_faces = midpoint_matrix(uv_level_faces, uv_refine.shape[0])
                uv_refine = uv_step @ uv_refine

        tangent_1, tangent_2 = tangent_matrices(topology)
        self.levels = int(levels)
        self.n_vertices = int(n_vertices)
        self.n_points = topology.n_vertices
        self.faces = topology.faces
        self.matrix = (limit_matrix(topology) @ refine).tocsr()
        self._tangent_matrix = sp.vstack([tangent_1 @ refine, tangent_2 @ refine]).tocsr()
        self.positions = SparseOperator(self.matrix, dtype=dtype, device=device)
        self.tangents = SparseOperator(self._tangent_matrix, dtype=dtype, device=device)
        if uv_refine is not None:
            self.uvs = (uv_refine @ np.asarray(uvs, dtype=np.float64)).astype(np.float32)
            self.uv_faces = uv_level_faces
        else:
            self.uvs = self.uv_faces = None

    @property
    def device(self) -> torch.device:
        return self.positions.device

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> LimitSurface:
        """Move the operators to another device and/or dtype (in place); returns self."""
        self.positions = self.positions.to(device, dtype)
        self.tangents = self.tangents.to(device, dtype)
        return self

    def __call__(self, control_vertices: torch.Tensor) -> torch.Tensor:
        """Limit positions [N_k,3] (or [B,N_k,3]) of control vertices [n,3] (or [B,n,3])."""
        return self.positions(control_vertices)

    def normals(self, control_vertices: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
        """Exact unit limit normals [N_k,3] (or [B,N_k,3]) at the limit points.

        They point to the side from which the faces run counter-clockwise. A degenerate
        tangent frame (a loose vertex, a collapsed ring) gives a zero vector.
        """
        both = self.tangents(control_vertices)
        t1, t2 = both[..., : self.n_points, :], both[..., self.n_points :, :]
        normal = torch.linalg.cross(t1, t2, dim=-1)
        return normal / normal.norm(dim=-1, keepdim=True).clamp_min(eps)


def _check_uvs(
    uvs: np.ndarray | None, uv_faces: np.ndarray | None, n_faces: int
) -> tuple[sp.csr_matrix | None, np.ndarray | None]:
    if uvs is None:
        if uv_faces is not None:
            raise ValueError("uv_faces was given without uvs")
        return None, None
    uvs = np.asarray(uvs)
    if uvs.ndim != 2 or uvs.shape[1] != 2:
        raise MeshError(f"uvs must be a [T,2] array, got shape {uvs.shape}")
    if not np.isfinite(uvs).all():
        bad = int(np.flatnonzero(~np.isfinite(uvs).all(axis=1))[0])
        raise MeshError(f"UV {bad} has a non-finite coordinate {tuple(uvs[bad].tolist())}")
    if uv_faces is None:
        raise ValueError("uvs need uv_faces: [F,3] indices into uvs for every face corner")
    uv_faces = np.asarray(uv_faces, dtype=np.int64)
    if uv_faces.shape != (n_faces, 3):
        raise MeshError(f"uv_faces must have shape ({n_faces}, 3), got {uv_faces.shape}")
    out_of_range = (uv_faces < 0) | (uv_faces >= len(uvs))
    if out_of_range.any():
        f = int(np.flatnonzero(out_of_range.any(axis=1))[0])
        raise MeshError(
            f"uv face {f} {tuple(uv_faces[f].tolist())} refers to a UV outside 0..{len(uvs) - 1}"
        )
    return sp.identity(len(uvs), format="csr"), uv_faces
