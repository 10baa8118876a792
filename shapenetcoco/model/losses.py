"""The paper's losses on the 11-channel layout (``data``: NOCS+mask 00, NOCS+mask 01, peel).

``mask_l2_loss`` (the paper's combined loss, L_m = L_v + L_o): per layer
``0.7 * BCE(mask) + 0.3 * (1/m) sum_{ground-truth mask} ||y - y_hat||_2`` (m =
masked pixels, the norm per pixel), plus ``0.3 *`` the same masked L2 of the
peeled colour over the layer-01 mask. Pixels outside a layer's ground-truth
mask add nothing to its L2 term. ``l2_loss``: the plain L2 of the paper's
Table 1, ``(1/n) sum ||y - y_hat||_2`` over all n pixels for both NOCS maps
and the peeled colour (masks not predicted). Both take (N, 11, H, W) or
(B, V, 11, H, W) predictions (masks as logits) and return (total, parts).

``peel=False`` leaves the peeled colour out of either loss (Table 1's "NOCS+Mask" row): the
network still has the three channels, untrained, and nothing reads them.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from .data import MASK_00, MASK_01, NOCS_00, NOCS_01, PEEL

W_MASK = 0.7
W_L2 = 0.3
LOSSES = ("mask-l2", "l2")


def pixel_norm(diff: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) -> (N, H, W) Euclidean norm over C, exactly 0 (and a 0 gradient) at 0."""
    sq = (diff * diff).sum(dim=1)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def masked_l2(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the pixels of ``mask`` (N, H, W) of the per-pixel L2 norm of pred - target."""
    norm = pixel_norm(pred - target) * mask
    return norm.sum() / mask.sum().clamp_min(1.0)


def _flat(pred: torch.Tensor, target: torch.Tensor):
    if pred.shape != target.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    if pred.dim() == 5:
        pred, target = pred.flatten(0, 1), target.flatten(0, 1)
    return pred, target


def mask_l2_loss(pred: torch.Tensor, target: torch.Tensor, w_mask: float = W_MASK, w_l2: float = W_L2,
                 peel: bool = True) -> tuple[torch.Tensor, dict[str, float]]:
    pred, target = _flat(pred, target)
    parts = {}
    total = pred.new_zeros(())
    for name, nocs, m in (("00", NOCS_00, MASK_00), ("01", NOCS_01, MASK_01)):
        mask = target[:, m]
        bce = F.binary_cross_entropy_with_logits(pred[:, m], mask)
        l2 = masked_l2(pred[:, nocs], target[:, nocs], mask)
        total = total + w_mask * bce + w_l2 * l2
        parts[f"bce_{name}"], parts[f"l2_{name}"] = float(bce.detach()), float(l2.detach())
    if peel:
        l2 = masked_l2(pred[:, PEEL], target[:, PEEL], target[:, MASK_01])
        total = total + w_l2 * l2
        parts["l2_peel"] = float(l2.detach())
    return total, parts


def l2_loss(pred: torch.Tensor, target: torch.Tensor, peel: bool = True) -> tuple[torch.Tensor, dict[str, float]]:
    pred, target = _flat(pred, target)
    parts = {}
    total = pred.new_zeros(())
    for name, ch in (("00", NOCS_00), ("01", NOCS_01), ("peel", PEEL))[:3 if peel else 2]:
        l2 = pixel_norm(pred[:, ch] - target[:, ch]).mean()
        total = total + l2
        parts[f"l2_{name}"] = float(l2.detach())
    return total, parts


def get(name: str, peel: bool = True):
    """The loss ``name`` (:data:`LOSSES`), with or without the peeled colour's term."""
    if name in ("mask-l2", "l2"):
        fn = mask_l2_loss if name == "mask-l2" else l2_loss
        return fn if peel else functools.partial(fn, peel=False)
    raise ValueError(f"loss must be one of {LOSSES}, got {name!r}")
