"""Checkers of notebook 04 (the network): the soft-margin triplet loss, PointNet's symmetric
function."""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..network import triplet_loss

from .base import (_call, _compare, _name, _passed, case_rng, checker, ExerciseFailed, NotAttempted,
                   ReferenceCalled, student_code)


@checker("mmn.network.triplet_loss", "mmn.network.soft_margin_triplet_loss")
def check_soft_margin_triplet_loss(fn: Callable) -> None:
    """``fn(p, q_pos, q_neg, alpha)`` (torch tensors (B, D)) -> the scalar loss
    ``mean ln(1 + exp(alpha (d_pos - d_neg)))`` with Euclidean distances (paper Eq. 1); it must be
    differentiable (same gradients as :func:`mmn.network.triplet_loss`)."""
    import torch

    name = _name(fn, "soft_margin_triplet_loss")
    ref = "mmn.network.triplet_loss"
    gen = torch.Generator().manual_seed(int(case_rng(0).integers(2 ** 31)))

    def unit(b, d):
        x = torch.randn(b, d, generator=gen, dtype=torch.float64)
        return x / x.norm(dim=1, keepdim=True)

    p = unit(8, 16)
    cases = [("8 triplets of unit descriptors, alpha = 5", p, unit(8, 16), unit(8, 16), 5.0),
             ("positives close to the anchors", p, (p + 0.05 * unit(8, 16)), unit(8, 16), 5.0),
             ("alpha = 1, 128-D", unit(32, 128), unit(32, 128), unit(32, 128), 1.0),
             ("descriptors far apart (not normalised): exp overflows", 1000 * unit(4, 8), -1000 * unit(4, 8), 0.1 * unit(4, 8), 5.0)]
    for case, a, qp, qn, alpha in cases:
        inputs = f"p, q_pos, q_neg of shape {tuple(a.shape)} (float64), alpha = {alpha}"
        args = [t.clone().requires_grad_(True) for t in (a, qp, qn)]
        try:
            with student_code():
                got = fn(*args, alpha=alpha)
        except ReferenceCalled:
            raise ReferenceCalled(f"{name} calls the kit's own loss on the hidden case {case!r}: the "
                                  "exercise asks you to write it yourself") from None
        except NotImplementedError:
            raise NotAttempted(f"{name} is not written yet: it raises NotImplementedError. Replace "
                               "'raise NotImplementedError()' in its cell with your code.") from None
        except Exception as e:  # noqa: BLE001
            raise ExerciseFailed(f"{name} raised {type(e).__name__}: {e}\n  case:     {case}\n  input:    {inputs}") from e
        ref_args = [t.clone().requires_grad_(True) for t in (a, qp, qn)]
        expected, d_pos, d_neg = triplet_loss(*ref_args, alpha=alpha)
        if not isinstance(got, torch.Tensor):
            raise ExerciseFailed(f"{name} should return a torch tensor (so that training can "
                                 f"backpropagate through it), got {type(got).__name__}")
        if got.numel() != 1:
            raise ExerciseFailed(f"{name} should return one number (the mean over the batch), got a "
                                 f"tensor of shape {tuple(got.shape)}\n  hint:     take .mean() over the triplets")

        def hint(g_val, d_pos=d_pos.detach(), d_neg=d_neg.detach(), alpha=alpha):
            v = float(np.asarray(g_val).reshape(-1)[0])
            sq = torch.nn.functional.softplus(alpha * (d_pos ** 2 - d_neg ** 2)).mean().item()
            if not np.isfinite(v):
                return "ln(1 + exp(x)) overflows for large x: use torch.nn.functional.softplus(x)"
            if np.isclose(v, sq, rtol=1e-6):
                return "use the Euclidean distance ||p - q||, not its square"
            if np.isclose(v, torch.nn.functional.softplus(alpha * (d_pos - d_neg)).sum().item(), rtol=1e-6):
                return "average over the triplets (mean), do not sum"
            if np.isclose(v, torch.nn.functional.softplus(alpha * (d_neg - d_pos)).mean().item(), rtol=1e-6):
                return "d = d_pos - d_neg: the loss must grow when the positive is FARTHER than the negative"
            return "L = mean over triplets of ln(1 + exp(alpha * (||p - q_pos|| - ||p - q_neg||)))"
        _compare(name, case, inputs, got.detach().reshape(()), expected.detach().numpy(), ref, "the loss",
                 atol=1e-9, rtol=1e-7, hint=hint)
        if not got.requires_grad:
            raise ExerciseFailed(f"{name}: the loss carries no gradient (case {case!r})\n  hint:     compute "
                                 "it with torch operations only (no .item(), .numpy() or float())")
        got.backward()
        expected.backward()
        for label, mine, theirs in zip(("p", "q_pos", "q_neg"), args, ref_args):
            gm = mine.grad if mine.grad is not None else torch.zeros_like(theirs.grad)
            _compare(name, case, inputs, gm.numpy(), theirs.grad.numpy(), ref, f"the gradient w.r.t. {label}",
                     atol=1e-7, rtol=1e-6, hint="compute the loss from the inputs with torch operations only")
    _passed(name, len(cases), ref, " (values and gradients)")


def pointnet_global_feature(points, W1, b1, W2, b2) -> np.ndarray:
    """A two-layer PointNet's global feature: the shared MLP ``relu(relu(x W1 + b1) W2 + b2)`` on
    every point, then the maximum over the points. ``points`` (B, N, 3) -> (B, H2). The reference
    of :func:`check_pointnet_global_feature`."""
    x = np.asarray(points, np.float64)
    h = np.maximum(x @ np.asarray(W1, np.float64) + np.asarray(b1, np.float64), 0.0)
    h = np.maximum(h @ np.asarray(W2, np.float64) + np.asarray(b2, np.float64), 0.0)
    return h.max(axis=1)


@checker("mmn.exercises.network.pointnet_global_feature")
def check_pointnet_global_feature(fn: Callable) -> None:
    """``fn(points (B, N, 3), W1 (3, H1), b1 (H1,), W2 (H1, H2), b2 (H2,))`` -> (B, H2): PointNet's
    shared per-point MLP (ReLU after both layers) and its symmetric function, the max-pool over
    the points (:func:`pointnet_global_feature`). Also checks that the feature does not depend on
    the order of the points and that the batch is kept apart."""
    name = _name(fn, "pointnet_global_feature")
    ref = "PointNet's shared MLP + max-pool (mmn.exercises.pointnet_global_feature)"
    g = case_rng(11)

    def weights(h1, h2):
        return (g.normal(0, 1, (3, h1)), g.normal(0, 0.1, h1), g.normal(0, 0.5, (h1, h2)), g.normal(0, 0.1, h2))

    pts = g.normal(0, 0.5, (2, 16, 3))
    cases = [("one volume of 8 points, 4 and 6 hidden units", g.normal(0, 0.5, (1, 8, 3)), weights(4, 6)),
             ("a batch of 2 volumes of 16 points", pts, weights(8, 5)),
             ("the same batch with its points shuffled (a set has no order)", pts[:, g.permutation(16)], None),
             ("3 volumes of different spreads, 256 points, 64 and 32 units",
              g.normal(0, 1, (3, 256, 3)) * np.array([0.1, 0.5, 1.0])[:, None, None], weights(64, 32))]
    last = None
    for case, x, w in cases:
        w = last if w is None else w
        last = w
        inputs = f"points of shape {x.shape}, W1 {w[0].shape}, b1 {w[1].shape}, W2 {w[2].shape}, b2 {w[3].shape}"
        got = _call(fn, name, case, (x.copy(), *[a.copy() for a in w]), inputs=inputs)
        expected = pointnet_global_feature(x, *w)

        def hint(got_f, x=x, w=w, expected=expected):
            h = np.maximum(np.maximum(x @ w[0] + w[1], 0) @ w[2] + w[3], 0)
            if got_f.shape == expected.shape and np.allclose(got_f, h.mean(axis=1)):
                return "the symmetric function is the MAXIMUM over the points, not the mean"
            if got_f.shape == expected.shape and np.allclose(got_f, h.sum(axis=1)):
                return "the symmetric function is the maximum over the points, not the sum"
            if got_f.shape == (x.shape[1], expected.shape[1]) or got_f.shape == (expected.shape[1],):
                return "pool over the points (axis 1) of each volume, keeping the batch axis"
            if got_f.shape == expected.shape and np.allclose(got_f, (x @ w[0] + w[1]).clip(0) @ w[2] + w[3]):
                return "apply the ReLU after the second layer too"
            return "h = relu(relu(points @ W1 + b1) @ W2 + b2) per point, then the maximum over the points"
        _compare(name, case, inputs, got, expected, ref, "the global feature", atol=1e-9, hint=hint)
    _passed(name, len(cases), ref, " (order of the points shuffled in one)")
