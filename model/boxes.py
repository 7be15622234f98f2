"""Box coding, nearest-BEV IoU and NMS.

Box layout, the one used throughout (keyframe lidar frame): ``(x, y, z, w, l, h, yaw)`` with the
centre in metres, the size w (across), l (along the heading), h in metres and the yaw in radians
about z (0 along +x); boxes with velocity append ``(vx, vy)`` in m/s.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

BOX_DIMS = 7
VELOCITY_DIMS = 2
CODE_DIMS = BOX_DIMS + VELOCITY_DIMS


class BoxCoder:
    """SECOND / PointPillars residual coding of boxes against anchors.

    dx = (x_g - x_a) / d_a, dy = (y_g - y_a) / d_a with d_a = sqrt(w_a^2 + l_a^2),
    dz = (z_g - z_a) / h_a, dw = log(w_g / w_a), dl = log(l_g / l_a), dh = log(h_g / h_a),
    dyaw = yaw_g - yaw_a, and the velocity as is (anchors do not move).
    """

    def encode(self, boxes: Tensor, anchors: Tensor) -> Tensor:
        """boxes (..., 9), anchors (..., 7) -> codes (..., 9)."""
        xa, ya, za, wa, la, ha, ra = anchors.unbind(-1)
        xg, yg, zg, wg, lg, hg, rg, vx, vy = boxes.unbind(-1)
        diag = torch.sqrt(wa**2 + la**2)
        return torch.stack([(xg - xa) / diag, (yg - ya) / diag, (zg - za) / ha, torch.log(wg / wa),
                            torch.log(lg / la), torch.log(hg / ha), rg - ra, vx, vy], dim=-1)

    def decode(self, codes: Tensor, anchors: Tensor) -> Tensor:
        """codes (..., 9), anchors (..., 7) -> boxes (..., 9)."""
        xa, ya, za, wa, la, ha, ra = anchors.unbind(-1)
        dx, dy, dz, dw, dl, dh, dr, vx, vy = codes.unbind(-1)
        diag = torch.sqrt(wa**2 + la**2)
        return torch.stack([dx * diag + xa, dy * diag + ya, dz * ha + za, torch.exp(dw) * wa,
                            torch.exp(dl) * la, torch.exp(dh) * ha, dr + ra, vx, vy], dim=-1)


def nearest_bev(boxes: Tensor) -> Tensor:
    """(N, >=7) -> (N, 4) axis-aligned BEV boxes x1, y1, x2, y2 after snapping yaw to 0 or 90 deg."""
    yaw = boxes[:, 6]
    turned = torch.abs(torch.sin(yaw)) > torch.abs(torch.cos(yaw))  # closer to 90 deg: swap w and l
    ext_x = torch.where(turned, boxes[:, 3], boxes[:, 4]) / 2  # l lies along x at yaw 0
    ext_y = torch.where(turned, boxes[:, 4], boxes[:, 3]) / 2
    return torch.stack([boxes[:, 0] - ext_x, boxes[:, 1] - ext_y, boxes[:, 0] + ext_x, boxes[:, 1] + ext_y], dim=1)


def aligned_iou(a: Tensor, b: Tensor) -> Tensor:
    """(N, 4), (M, 4) axis-aligned boxes x1, y1, x2, y2 -> IoU (N, M)."""
    lo = torch.maximum(a[:, None, :2], b[None, :, :2])
    hi = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (hi - lo).clamp(min=0).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).prod(-1)
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp(min=1e-9)


def nearest_bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU (N, M) of boxes (N, >=7) and (M, >=7) in the nearest-BEV approximation."""
    return aligned_iou(nearest_bev(a), nearest_bev(b))


def nms(boxes: Tensor, scores: Tensor, iou_threshold: float, max_out: int | None = None) -> Tensor:
    """Greedy NMS on nearest-BEV IoU: indices of the kept boxes (N, >=7), best score first."""
    order = torch.argsort(scores, descending=True, stable=True)
    if order.numel() == 0:
        return order
    iou = nearest_bev_iou(boxes[order], boxes[order])
    suppressed = torch.zeros(order.numel(), dtype=torch.bool, device=boxes.device)
    keep = []
    for i in range(order.numel()):
        if suppressed[i]:
            continue
        keep.append(i)
        if max_out is not None and len(keep) >= max_out:
            break
        suppressed |= iou[i] > iou_threshold
    return order[torch.as_tensor(keep, dtype=torch.long, device=boxes.device)]


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, >=7) boxes -> (N, 4, 2) corners of their rotated BEV rectangles, counter-clockwise."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, np.shape(boxes)[-1])
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    half_l, half_w = boxes[:, 4] / 2, boxes[:, 3] / 2
    along = np.stack([c, s], 1)  # the heading: l lies along it
    across = np.stack([-s, c], 1)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)  # (along, across) per corner
    return (boxes[:, None, :2] + signs[None, :, 0:1] * (half_l[:, None, None] * along[:, None])
            + signs[None, :, 1:2] * (half_w[:, None, None] * across[:, None]))


def bev_overlaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) bool: whether the rotated BEV rectangles of boxes a (N, >=7) and b (M, >=7) overlap
    (separating axis test; touching counts as overlapping), as SECOND's collision test."""
    ca, cb = bev_corners(a), bev_corners(b)
    if not len(ca) or not len(cb):
        return np.zeros((len(ca), len(cb)), bool)
    # the candidate separating axes: each rectangle's two edge directions, (N or M, 2, 2)
    axes_a = np.stack([ca[:, 1] - ca[:, 0], ca[:, 3] - ca[:, 0]], 1)
    axes_b = np.stack([cb[:, 1] - cb[:, 0], cb[:, 3] - cb[:, 0]], 1)
    n, m = len(ca), len(cb)
    axes = np.concatenate([np.broadcast_to(axes_a[:, None], (n, m, 2, 2)),
                           np.broadcast_to(axes_b[None], (n, m, 2, 2))], 2)  # (N, M, 4, 2)
    pa = np.einsum("nmkd,ncd->nmkc", axes, ca)  # (N, M, 4 axes, 4 corners)
    pb = np.einsum("nmkd,mcd->nmkc", axes, cb)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)
