"""Skill-space objective: trajectory-similarity-weighted Soft-Nearest-Neighbour loss, waypoint losses.

Notation (batch of B samples, i, j, k index samples):
    z_i        skill embedding of sample i, L2-normalised, (B, d)
    F_i        its future state features over the skill horizon, relative to its current ones, (B, H, F)
    d_ij       = ||z_i - z_j||²                                         (embedding distance)
    D_ij       = mean_{h, f} ((F_i[h, f] - F_j[h, f]) / s_f)²            (future-trajectory distance)
    s_f        RMS of feature f's displacement over one skill horizon in the training data
    w_ij       = exp(-D_ij / sigma)                     in (0, 1]        (trajectory similarity)

    L_SNN = 1/B sum_i  -log(  sum_{j != i} w_ij exp(-d_ij / T)  /  sum_{k != i} exp(-d_ik / T)  )

With binary w (same label = 1, else 0) this is Frosst et al.'s Soft-Nearest-Neighbour loss; the
continuous weights make "neighbours" the samples whose futures look alike, so minimising it pulls
together embeddings of similar futures and pushes dissimilar ones apart. The ratio is <= 1 (w <= 1), so
L_SNN >= 0, and it is 0 only when all probability mass sits on samples with identical futures.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def trajectory_similarity(future: Tensor, bandwidth: float, scale: Tensor | None = None) -> Tensor:
    """w_ij = exp(-D_ij / bandwidth) with D_ij the mean squared gap of two futures.

    Args:
        future: (B, H, F) future trajectories over the whole horizon, each relative to its own current
            state. Every step counts: a future that runs past its episode's end holds the final state
            there (the robot rests), so it compares as "not moving" rather than being left out — leaving
            steps out would make a sample with no valid step a perfect (D = 0) neighbour of every other.
        scale: optional (F,) typical size of a horizon's displacement per feature; gaps are measured in
            these units, so "how different are two motions" does not depend on how far apart states lie
            across the whole dataset.
    Returns:
        (B, B) similarity in (0, 1], 1 on the diagonal.
    """
    if scale is not None:
        future = future / scale
    diff = (future[:, None] - future[None, :]).pow(2)  # (B, B, H, F)
    return torch.exp(-diff.mean(dim=(-1, -2)) / bandwidth)


def weighted_snn_loss(z: Tensor, weights: Tensor, temperature: float, anchors: slice | None = None) -> Tensor:
    """The weighted Soft-Nearest-Neighbour loss of the module docstring.

    Args:
        z: (B, d) embeddings (normalised by the caller).
        weights: (B, B) similarities w_ij in [0, 1]; the diagonal is ignored.
        temperature: T > 0.
        anchors: rows i the loss averages over (default all). Multi-process training passes the whole
            global batch as neighbours and its own samples as anchors.
    Returns:
        scalar loss; 0 for B < 2 (no neighbours to compare).
    """
    b = z.shape[0]
    if b < 2:
        return z.sum() * 0.0
    dist = torch.cdist(z, z).pow(2)  # (B, B)
    logits = -dist / temperature
    eye = torch.eye(b, dtype=torch.bool, device=z.device)
    logits = logits.masked_fill(eye, float("-inf"))
    log_denominator = torch.logsumexp(logits, dim=1)  # (B,)
    # log sum_j w_ij exp(l_ij): log w is -inf where w = 0, which logsumexp handles.
    log_w = torch.log(weights.clamp_min(0.0)).masked_fill(eye, float("-inf"))
    log_numerator = torch.logsumexp(logits + log_w, dim=1)  # (B,)
    # A row whose weights are all 0 (no similar future in the batch) carries no neighbour information.
    has_neighbour = torch.isfinite(log_numerator)
    per_sample = (log_denominator - log_numerator).masked_fill(~has_neighbour, 0.0)
    if anchors is not None:
        per_sample, has_neighbour = per_sample[anchors], has_neighbour[anchors]
    return per_sample.sum() / has_neighbour.sum().clamp_min(1)


def gather_across_processes(*tensors: Tensor) -> tuple[list[Tensor], slice]:
    """Concatenate each (B, ...) tensor over all training processes (gradients flow back to their owners);
    returns them and the slice of this process's rows. A single process gets its tensors back."""
    dist = torch.distributed
    b = tensors[0].shape[0]
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return list(tensors), slice(0, b)
    from torch.distributed.nn.functional import all_gather

    rank = dist.get_rank()
    out = []
    for t in tensors:
        parts = all_gather(t) if t.requires_grad else _gather_no_grad(t)
        out.append(torch.cat(parts))
    return out, slice(rank * b, (rank + 1) * b)


def _gather_no_grad(t: Tensor) -> list[Tensor]:
    parts = [torch.empty_like(t) for _ in range(torch.distributed.get_world_size())]
    torch.distributed.all_gather(parts, t.contiguous())
    return parts


def waypoint_losses(pred: Tensor, target: Tensor, pose_dims: int, valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """MSE on the pose part and on the gripper part of predicted waypoints (normalised state space).

    Args:
        pred, target: (B, Q, S) waypoints for Q query times.
        valid: optional (B, Q) mask of queries that count (HierVLA clamps targets to the episode
            instead, so it passes None).
    Returns:
        (pose_loss, gripper_loss) scalars.
    """
    err = (pred - target).pow(2)  # (B, Q, S)
    pose = err[..., :pose_dims].mean(-1)  # (B, Q)
    grip = err[..., pose_dims:].mean(-1)
    if valid is None:
        return pose.mean(), grip.mean()
    m = valid.to(err.dtype)
    n = m.sum().clamp_min(1.0)
    return (pose * m).sum() / n, (grip * m).sum() / n


def masked_flow_loss(pred_velocity: Tensor, target_velocity: Tensor, action_is_pad: Tensor | None) -> Tensor:
    """Flow-matching regression over an action chunk; padded steps (past an episode's end) are ignored.

    Args:
        pred_velocity, target_velocity: (B, T, A).
        action_is_pad: (B, T) bool or None.
    """
    err = F.mse_loss(pred_velocity, target_velocity, reduction="none").mean(-1)  # (B, T)
    if action_is_pad is None:
        return err.mean()
    keep = (~action_is_pad).to(err.dtype)
    return (err * keep).sum() / keep.sum().clamp_min(1.0)
