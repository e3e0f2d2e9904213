"""A slow, obviously correct soft silhouette rasteriser in pure torch.

The independent check of the Mitsuba masks in tests and the baseline of
`ponymitsuba bench render`. Every face is projected with the pinhole model of
`ponymitsuba.scenes.camera`. A pixel centre inside any projected face has
coverage 1; outside, ``sigmoid(-d / sigma)`` with ``d`` its distance in pixels
to the nearest face (the exact distance to the union). Binarised at 0.5 this
is exactly point-sampled rasterisation; the soft outer edge carries the
gradient. (SoftRas' ``1 - prod(1 - coverage)`` grows the mask where many
faces meet the silhouette: about half a pixel on a sphere.)
Work is split into square tiles and each tile only sees the faces whose
bounding box (grown by the sigmoid's reach) overlaps it.
"""

from __future__ import annotations

import math

import torch


def project(vertices: torch.Tensor, world_to_camera: torch.Tensor, fov_deg: float, width: int, height: int) -> torch.Tensor:
    """[B, V, 3] world points -> [B, V, 3] (u, v, depth): pixels (u right, v down) and camera z."""
    cam = vertices @ world_to_camera[:, :3, :3].transpose(1, 2) + world_to_camera[:, None, :3, 3]
    focal = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    z = cam[..., 2]
    u = focal * cam[..., 0] / z + 0.5 * width
    v = focal * cam[..., 1] / z + 0.5 * height
    return torch.stack([u, v, z], dim=-1)


def _point_segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """p: [P, 1, 2]; a, b: [1, F, 2] -> [P, F] Euclidean distances to segments ab."""
    ab = b - a
    t = ((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
    closest = a + t.clamp(0.0, 1.0)[..., None] * ab
    return (p - closest).norm(dim=-1)


def _tile_coverage(pixels: torch.Tensor, tri: torch.Tensor, sigma: float) -> torch.Tensor:
    """pixels: [P, 2]; tri: [F, 3, 2] -> [P] coverage of the union of the triangles."""
    p = pixels[:, None, :]
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]

    def edge(e0, e1):
        return (e1[..., 0] - e0[..., 0]) * (p[..., 1] - e0[..., 1]) - (e1[..., 1] - e0[..., 1]) * (p[..., 0] - e0[..., 0])

    w0, w1, w2 = edge(b, c), edge(c, a), edge(a, b)
    inside = ((w0 >= 0) & (w1 >= 0) & (w2 >= 0)) | ((w0 <= 0) & (w1 <= 0) & (w2 <= 0))
    dist = torch.minimum(torch.minimum(_point_segment_distance(p, a, b), _point_segment_distance(p, b, c)), _point_segment_distance(p, c, a))
    outside = torch.sigmoid(-dist.min(dim=1).values / sigma)
    return torch.where(inside.any(dim=1), torch.ones_like(outside), outside)


def soft_silhouette(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    world_to_camera: torch.Tensor,
    width: int = 128,
    height: int = 128,
    fov_deg: float = 25.0,
    sigma: float = 0.25,
    tile: int = 8,
) -> torch.Tensor:
    """Soft masks of B posed meshes.

    Args:
        vertices: [B, V, 3] world positions.
        faces: [F, 3] vertex indices.
        world_to_camera: [B, 4, 4] (or [4, 4]) OpenCV-axes camera poses.
        sigma: sharpness in pixels; 0.25 px gives an edge about one pixel wide.
        tile: tile side in pixels.

    Returns:
        [B, H, W] masks in [0, 1], differentiable w.r.t. vertices and cameras.
    """
    if world_to_camera.dim() == 2:
        world_to_camera = world_to_camera.expand(vertices.shape[0], 4, 4)
    uvz = project(vertices, world_to_camera, fov_deg, width, height)  # [B, V, 3]
    reach = 8.0 * sigma  # sigmoid(-8) ~ 3e-4: faces farther than this cannot matter
    out = []
    for b in range(vertices.shape[0]):
        tri = uvz[b][faces]  # [F, 3, 3]
        in_front = (tri[..., 2] > 1e-6).all(dim=1)
        tri2 = tri[in_front][..., :2]
        lo = tri2.min(dim=1).values.detach() - reach
        hi = tri2.max(dim=1).values.detach() + reach
        rows = []
        for y0 in range(0, height, tile):
            cols = []
            for x0 in range(0, width, tile):
                y1, x1 = min(y0 + tile, height), min(x0 + tile, width)
                hit = (lo[:, 0] <= x1) & (hi[:, 0] >= x0) & (lo[:, 1] <= y1) & (hi[:, 1] >= y0)
                ys, xs = torch.meshgrid(torch.arange(y0, y1) + 0.5, torch.arange(x0, x1) + 0.5, indexing="ij")
                if hit.any():
                    pixels = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1).to(tri2.dtype)
                    cov = _tile_coverage(pixels, tri2[hit], sigma).reshape(y1 - y0, x1 - x0)
                else:
                    cov = torch.zeros(y1 - y0, x1 - x0, dtype=tri2.dtype)
                cols.append(cov)
            rows.append(torch.cat(cols, dim=1))
        out.append(torch.cat(rows, dim=0))
    return torch.stack(out)
