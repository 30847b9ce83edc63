"""Social-Implicit's G-distance and G-angle terms for many windows at once, with their
gradient computed in the same pass (``social_implicit_train.social_terms`` is the
one-window reference, which autograd differentiates).

The terms are means over all P x P ordered pairs of a window's P = 12 N displacement
vectors. Autograd keeps a dozen P x P matrices per window for the backward pass and
walks them again; here the pairs are visited once, in blocks of rows small enough to stay
in cache, and each block adds its share of the gradient with respect to the predicted
vectors, which backward only scales. The formulas are autograd's for the reference
(``cdist`` without the matrix-product shortcut, ``clamp``'s gradient passing at its
bounds, ``acos``'s -1 / sqrt(1 - c^2), a zero gradient where a distance or ``abs``'s
argument is 0), so values and gradients equal the reference's up to float64 rounding.
"""

from __future__ import annotations

import torch

EPS = 1e-8  # upstream's clamps of the norms and the cosines (social_implicit_train.EPS)
HI = 1 - EPS  # -HI is the lower bound of the cosines: -1 + EPS exactly
BLOCK = 1 << 15  # pairs per block (b x rows x P doubles): a few such matrices fit in cache


def _unit(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    norm = x.norm(dim=-1, keepdim=True)
    return x / norm.clamp_min(EPS), norm


def _terms(p: torch.Tensor, t: torch.Tensor, grad: bool):
    """Sums over pairs of |distance difference| and |angle difference|, (b,) each, and
    their gradients with respect to p (b, P, 2) each (None without ``grad``)."""
    b, n, _ = p.shape
    up, norm = _unit(p)
    ut, _ = _unit(t)
    up_t, ut_t = up.transpose(1, 2).contiguous(), ut.transpose(1, 2).contiguous()
    p0, p1, t0, t1 = p[..., 0], p[..., 1], t[..., 0], t[..., 1]
    dist = p.new_zeros(b)
    angle = p.new_zeros(b)
    g_dist = torch.zeros_like(p) if grad else None
    g_unit = torch.zeros_like(p) if grad else None
    rows = max(1, BLOCK // max(1, b * n))
    for r0 in range(0, n, rows):
        r = slice(r0, min(n, r0 + rows))
        # distances: sqrt of the summed squared differences, as cdist's exact mode
        dp = p0[:, r, None] - p0[:, None, :]
        dp.mul_(dp).addcmul_(*(2 * [p1[:, r, None] - p1[:, None, :]])).sqrt_()
        dt = t0[:, r, None] - t0[:, None, :]
        dt.mul_(dt).addcmul_(*(2 * [t1[:, r, None] - t1[:, None, :]])).sqrt_()
        diff = dt.neg_().add_(dp)
        dist += diff.abs().sum((1, 2))
        if grad:
            # d|dp - dt| / dp_ij = sign, and d dp_ij / d p_i = (p_i - p_j) / dp_ij (0 at
            # dp_ij = 0); each pair counts twice (ij and ji), cdist(p, p) differentiates
            # both arguments
            s = diff.sign_().div_(dp).masked_fill_(dp == 0, 0)
            g_dist[:, r] += p[:, r] * s.sum(2, keepdim=True) - torch.bmm(s, p)
            del s
        # angles: acos of the clamped cosine of the normalised vectors
        cp = torch.bmm(up[:, r], up_t)
        inside = cp.abs() <= HI if grad else None
        cp.clamp_(-HI, HI)
        ct = torch.bmm(ut[:, r], ut_t).clamp_(-HI, HI)
        da = torch.acos(cp).sub_(ct.acos_())
        angle += da.abs().sum((1, 2))
        if grad:
            # d acos(c) / dc = -1 / sqrt(1 - c^2) where the clamp passes the gradient
            factor = cp.mul_(cp).neg_().add_(1).rsqrt_().neg_()
            f = da.sign_().mul_(factor).mul_(inside)
            # c_ij = u_i . u_j: the row block's u_i and every u_j (the block's columns)
            g_unit[:, r] += torch.bmm(f, up)
            g_unit += torch.bmm(f.transpose(1, 2), up[:, r])
    if not grad:
        return dist, angle, None, None
    # through u = x / max(|x|, EPS): (g - u (u . g)) / |x|, or g / EPS below the clamp
    radial = (up * g_unit).sum(-1, keepdim=True)
    g_angle = torch.where(norm >= EPS, (g_unit - up * radial) / norm, g_unit / EPS)
    return dist, angle, 2 * g_dist, g_angle


class _SocialTerms(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pred: torch.Tensor, target: torch.Tensor):
        pairs = pred.shape[1] ** 2
        dist, angle, gd, ga = _terms(pred.detach(), target.detach(), ctx.needs_input_grad[0])
        if gd is not None:
            ctx.save_for_backward(gd / pairs, ga / pairs)
        return dist / pairs, angle / pairs

    @staticmethod
    def backward(ctx, grad_dist: torch.Tensor, grad_angle: torch.Tensor):
        gd, ga = ctx.saved_tensors
        return grad_dist[:, None, None] * gd + grad_angle[:, None, None] * ga, None


def social_terms(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(g_distance, g_angle), (b,) each, of windows with the same number P of vectors:
    pred, target (b, P, 2); differentiable in pred."""
    if pred.shape != target.shape or pred.dim() != 3 or pred.shape[-1] != 2:
        raise ValueError(
            f"pred and target must both be (b, P, 2), got {pred.shape}, {target.shape}"
        )
    return _SocialTerms.apply(pred, target)
