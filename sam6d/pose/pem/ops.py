"""Point-cloud ops of the official PEM (pointnet2 CUDA kernels), in pure PyTorch.

Semantics follow the official kernels (Official: PEM/model/pointnet2/pointnet2_utils.py:
furthest_point_sample, gather_operation, ball_query, QueryAndGroup) so the released weights see the same inputs:
farthest point sampling, gather, ball query and grouping, plus the official squared-distance
expansion. Device and dtype follow the inputs.
"""

from __future__ import annotations

import torch

from sam6d.errors import InputError

__all__ = [
    "pairwise_sq_distance",
    "furthest_point_sample",
    "gather_points",
    "ball_query",
    "ball_query_multi",
    "group_points",
    "query_and_group",
]

# Elements of the (B, chunk, N) distance tensor in ball_query (16 MB of float32).
_BALL_QUERY_CHUNK_ELEMENTS = 1 << 22
# From this many points on, CPU farthest point sampling skips far blocks (same result, fps_cpu.py).
_FPS_BLOCKED_MIN_POINTS = 16384


def _check_points(name: str, x: torch.Tensor, dims: int = 3) -> None:
    if not torch.is_tensor(x) or x.dim() != 3 or x.shape[-1] != dims:
        shape = tuple(x.shape) if torch.is_tensor(x) else type(x).__name__
        raise InputError(f"{name} must be a (B, N, {dims}) tensor, got {shape}; add a batch dimension with x[None]")
    if not x.is_floating_point():
        raise InputError(f"{name} must be a floating-point tensor, got {x.dtype}; convert it with .float()")


def pairwise_sq_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared distances (B, N, M) between x (B, N, 3) and y (B, M, 3), any matching leading dims.

    Uses the official expansion ``|x|^2 - 2 x.y + |y|^2`` clamped at 0, bit-compatible with the
    official function (Official: PEM/utils/model_utils.py:pairwise_distance). It loses precision far
    from the origin (fp32 squared-distance error ~1e-7 |p|^2);
    that is kept on purpose, the weights were trained with it.
    """
    if x.shape[-1] != y.shape[-1]:
        raise InputError(
            f"pairwise_sq_distance: last dims differ ({x.shape[-1]} vs {y.shape[-1]}); "
            "pass points of the same dimension"
        )
    xy = torch.matmul(x, y.transpose(-1, -2))
    x2 = torch.sum(x**2, dim=-1).unsqueeze(-1)
    y2 = torch.sum(y**2, dim=-1).unsqueeze(-2)
    return (x2 - 2 * xy + y2).clamp(min=0.0)


@torch.no_grad()
def furthest_point_sample(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """Farthest point sampling: xyz (B, N, 3) -> indices (B, npoint) int64.

    Official semantics: start at index 0, running minimum squared distance initialised to 1e10,
    each step picks the first argmax. If npoint > N the tail degenerates to index 0 (all
    distances become 0), as in the official kernel. Cost O(npoint * N) in vectorised steps; large
    finite CPU clouds use `fps_cpu.furthest_point_sample_blocked`, which gives the same indices.
    """
    _check_points("xyz", xyz)
    B, N, _ = xyz.shape
    if N == 0:
        raise InputError("furthest_point_sample: xyz has no points; pass at least one point per batch element")
    if int(npoint) < 1:
        raise InputError(f"furthest_point_sample: npoint must be >= 1, got {npoint}")
    npoint = int(npoint)
    if (
        xyz.device.type == "cpu"
        and xyz.dtype in (torch.float32, torch.float64)
        and N >= _FPS_BLOCKED_MIN_POINTS
        and bool(torch.isfinite(xyz).all())
    ):
        from .fps_cpu import furthest_point_sample_blocked

        clouds = xyz.detach().numpy()
        return torch.stack([torch.from_numpy(furthest_point_sample_blocked(c, npoint)) for c in clouds])
    # Coordinates as three contiguous (B, N) planes: each step is then a few passes over N floats.
    planes = [c.contiguous() for c in xyz.unbind(-1)]
    temp = torch.full((B, N), 1e10, dtype=xyz.dtype, device=xyz.device)
    dist = torch.empty_like(temp)
    buf = torch.empty_like(temp)
    idx = torch.zeros((B, npoint), dtype=torch.int64, device=xyz.device)
    last = torch.zeros((B, 1), dtype=torch.int64, device=xyz.device)
    for i in range(1, npoint):
        # dist = ((x - x_last)^2 + (y - y_last)^2) + (z - z_last)^2, same order as the reference sum.
        for k, p in enumerate(planes):
            out = dist if k == 0 else buf
            torch.sub(p, torch.gather(p, 1, last), out=out)
            out.mul_(out)
            if k:
                dist.add_(buf)
        torch.minimum(temp, dist, out=temp)
        last = torch.argmax(temp, dim=1, keepdim=True)
        idx[:, i : i + 1] = last
    return idx


def gather_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of x (B, N, C) at idx (B, M) -> (B, M, C) (the official gather_operation, channels last)."""
    if x.dim() != 3 or idx.dim() != 2 or idx.shape[0] != x.shape[0]:
        raise InputError(
            f"gather_points: expected x (B, N, C) and idx (B, M), got {tuple(x.shape)} and {tuple(idx.shape)}"
        )
    return torch.gather(x, 1, idx.long().unsqueeze(-1).expand(-1, -1, x.shape[-1]))


@torch.no_grad()
def ball_query(centres: torch.Tensor, xyz: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """Neighbour indices (B, M, nsample) int64 of centres (B, M, 3) among xyz (B, N, 3).

    The first ``nsample`` points (in index order) with squared distance strictly below
    radius^2 (float32 threshold, distances in the input dtype); unused slots repeat the first
    hit; a ball without any point is all zeros. Chunked over centres to bound memory.
    """
    return ball_query_multi(centres, xyz, [(radius, nsample)])[0]


@torch.no_grad()
def ball_query_multi(centres: torch.Tensor, xyz: torch.Tensor, specs: list[tuple[float, int]]) -> list[torch.Tensor]:
    """:func:`ball_query` for several (radius, nsample) at once, sharing the distance computation."""
    _check_points("centres", centres)
    _check_points("xyz", xyz)
    if centres.shape[0] != xyz.shape[0]:
        raise InputError(
            f"ball_query: batch sizes differ (centres {centres.shape[0]}, xyz {xyz.shape[0]}); pass matching batches"
        )
    if any(int(ns) < 1 for _, ns in specs):
        raise InputError(f"ball_query: nsample must be >= 1, got {[ns for _, ns in specs]}")
    B, M, _ = centres.shape
    N = xyz.shape[1]
    device = xyz.device
    outs = [torch.zeros((B, M, int(ns)), dtype=torch.int64, device=device) for _, ns in specs]
    if N == 0 or M == 0:
        return outs
    thrs = [torch.tensor(float(r) * float(r), dtype=torch.float32).to(xyz.dtype).item() for r, _ in specs]
    planes = [c.contiguous() for c in xyz.unbind(-1)]
    chunk = max(1, _BALL_QUERY_CHUNK_ELEMENTS // max(1, B * N))
    for s in range(0, M, chunk):
        c = centres[:, s : s + chunk]
        cm = c.shape[1]
        d = None
        for k, p in enumerate(planes):
            diff = c[:, :, k : k + 1] - p[:, None, :]
            d = diff * diff if d is None else d + diff * diff
        assert d is not None  # points are (B, N, 3): three planes
        for out, thr, (_, ns) in zip(outs, thrs, specs):
            out[:, s : s + cm] = _first_hits((d < thr).view(B * cm, N), int(ns)).view(B, cm, -1)
    return outs


def _first_hits(inside: torch.Tensor, nsample: int) -> torch.Tensor:
    """Rows (R, N) bool -> (R, nsample): the first nsample True columns, padded with the first (0 if none)."""
    R = inside.shape[0]
    row, col = inside.nonzero(as_tuple=True)  # row-major: columns ascend within a row
    counts = torch.bincount(row, minlength=R)
    rank = torch.arange(row.numel(), device=inside.device) - (torch.cumsum(counts, 0) - counts)[row]
    keep = rank < nsample
    rows = torch.zeros(R, nsample, dtype=torch.int64, device=inside.device)
    rows[row[keep], rank[keep]] = col[keep]
    slots = torch.arange(nsample, device=inside.device)
    return torch.where(slots < counts[:, None], rows, rows[:, :1])


def group_points(xyz: torch.Tensor, centres: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Channel-last neighbourhoods (B, M, S, 6) = [nbr - centre (3), nbr (3)] for idx (B, M, S)."""
    B, M, S = idx.shape
    nbr = gather_points(xyz, idx.reshape(B, M * S)).reshape(B, M, S, 3)
    return torch.cat([nbr - centres.unsqueeze(2), nbr], dim=-1)


def query_and_group(xyz: torch.Tensor, centres: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """Grouped neighbourhoods (B, 6, M, nsample): channels [nbr - centre (3), nbr (3)].

    The official ``QueryAndGroup(radius, nsample, use_xyz=True)(xyz, centres, xyz^T)``.
    """
    idx = ball_query(centres, xyz, radius, nsample)  # (B, M, S)
    return group_points(xyz, centres, idx).permute(0, 3, 1, 2).contiguous()
