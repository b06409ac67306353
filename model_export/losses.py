"""The paper's losses: L1 on normalised coordinates, and the listwise AP loss for confidence."""
from __future__ import annotations

import torch


def ap_loss(score: torch.Tensor, label: torch.Tensor, bins: int = 25) -> torch.Tensor:
    """1 - differentiable average precision of ``score`` in [0, 1] ranking ``label`` (bool) first.

    Scores are soft-assigned to ``bins`` quantisation bins with triangular kernels (Revaud et al.,
    "Learning with average precision", ICCV 2019); precision and recall per bin then follow from
    cumulative sums, so the whole ranking is scored at once rather than pair by pair."""
    s = score.reshape(-1)
    y = label.reshape(-1).float()
    if y.sum() < 1:
        return s.sum() * 0.0
    centres = torch.linspace(1, 0, bins, device=s.device)               # high scores first
    q = torch.clamp(1 - torch.abs(s[:, None] - centres[None]) * (bins - 1), min=0)   # (n, bins)
    n_pos = (q * y[:, None]).sum(0)
    n_all = q.sum(0)
    prec = torch.cumsum(n_pos, 0) / torch.clamp(torch.cumsum(n_all, 0), min=1e-8)
    rec = n_pos / y.sum()
    return 1 - (prec * rec).sum()


def masked_l1(pred: torch.Tensor, target: torch.Tensor, cap: float | None = None) -> torch.Tensor:
    """Mean L1 over cells whose target is known (finite); (B, 3, h, w) tensors.

    ``cap`` truncates each element's error (our deviation from the paper's plain L1): a cell whose
    coordinate is off by more than ``cap`` normalised units (about 1 m at the coarsest level, 25 cm at
    the finest) was matched to the wrong surface and no head can mend it from the volume; letting its
    gradient vanish keeps the head's capacity for the cells it can refine."""
    ok = torch.isfinite(target).all(1, keepdim=True).expand_as(target)
    if ok.sum() == 0:
        return pred.sum() * 0.0
    err = torch.abs(pred[ok] - target[ok])
    if cap is not None:
        err = torch.clamp(err, max=cap)
    return err.mean()
