"""Multimodal forecasts: K whole-trajectory modes, each a sequence of bivariate Gaussians over the
horizon, with mode probabilities (MTP-style: one decoder, one head that outputs every mode).

Shapes: ``params`` ``(B, K, H, 5)`` per mode and step (mu_s, mu_d [m], sigma_s, sigma_d [m], rho);
``log_prob`` ``(B, K)`` the modes' log-probabilities; ``target`` ``(B, H, 2)`` [m].

Two training losses, per sample and normalised by ``H`` so that K = 1 gives the unimodal model's
mean per-step NLL:

* ``mixture``: the mixture's negative log-likelihood ``-log sum_k pi_k prod_h N(y_h; k, h) / H``;
  each mode's gradient is weighted by its posterior responsibility (a soft assignment).
* ``wta`` (relaxed winner takes all, Rupprecht et al., ICCV 2017): the mode with the smallest squared
  displacement error over the horizon takes the regression loss with weight ``1 - eps``, the others
  share ``eps`` (so that a mode that never wins is still drawn towards the data instead of lying
  unused), and the probabilities learn to name the winner:
  ``-(log pi_k* + sum_k w_k log N(y; k)) / H``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from povl.models.config import MODE_LOSSES
from povl.models.gaussian import bivariate_nll

WTA_RELAX = 0.05  # eps: the losing modes' share of the regression loss


def trajectory_log_likelihood(params: Tensor, target: Tensor) -> Tensor:
    """``(B, K)``: each mode's log-likelihood of the whole ``target`` trajectory (steps independent)."""
    return -bivariate_nll(params, target[:, None]).sum(dim=-1)


def mixture_nll(params: Tensor, log_prob: Tensor, target: Tensor) -> Tensor:
    """``(B,)`` the mixture's negative log-likelihood of ``target``, per step (divided by ``H``)."""
    joint = log_prob + trajectory_log_likelihood(params, target)
    return -torch.logsumexp(joint, dim=-1) / target.shape[1]


def winner(params: Tensor, target: Tensor) -> Tensor:
    """``(B,)`` the mode whose means lie closest to ``target`` (sum of squared displacement errors)."""
    return ((params[..., :2] - target[:, None]) ** 2).sum(dim=(-1, -2)).argmin(dim=-1)


def wta_loss(params: Tensor, log_prob: Tensor, target: Tensor, relax: float = WTA_RELAX) -> Tensor:
    """``(B,)`` the relaxed winner-takes-all loss, per step (divided by ``H``); ``relax`` is eps."""
    modes = params.shape[1]
    best = winner(params, target)
    weight = torch.full_like(log_prob, relax / max(modes - 1, 1))
    weight.scatter_(1, best[:, None], 1.0 - relax if modes > 1 else 1.0)
    fit = -(weight * trajectory_log_likelihood(params, target)).sum(dim=-1)
    return (fit - log_prob.gather(1, best[:, None])[:, 0]) / target.shape[1]


def mode_loss(kind: str, params: Tensor, log_prob: Tensor, target: Tensor) -> Tensor:
    """``(B,)`` the training loss ``kind`` (see the module)."""
    if kind == "mixture":
        return mixture_nll(params, log_prob, target)
    if kind == "wta":
        return wta_loss(params, log_prob, target)
    raise ValueError(f"mode loss must be one of {MODE_LOSSES}, not {kind!r}")


def moment_match(params: Tensor, log_prob: Tensor) -> Tensor:
    """``(B, H, 5)`` the single Gaussian per step with the mixture's mean and covariance.

    Mean ``sum_k pi_k mu_k``; covariance ``sum_k pi_k (C_k + (mu_k - mu)(mu_k - mu)^T)``: the modes'
    own spread plus their spread about each other, so a unimodal consumer (the planner, the guard, the
    calibration) sees the whole mixture's doubt.
    """
    pi = log_prob.exp()[..., None, None]  # (B, K, 1, 1)
    mu_k, sigma_k, rho_k = params[..., :2], params[..., 2:4], params[..., 4:5]
    mu = (pi * mu_k).sum(dim=1)
    offset = mu_k - mu[:, None]
    var = (pi * (sigma_k**2 + offset**2)).sum(dim=1)
    cov = (pi * (rho_k * sigma_k[..., :1] * sigma_k[..., 1:2] + offset[..., :1] * offset[..., 1:2])).sum(dim=1)
    sigma = var.sqrt()
    rho = cov / (sigma[..., :1] * sigma[..., 1:2])
    return torch.cat([mu, sigma, rho], dim=-1)


def sample_unimodal(params: Tensor, samples: int, generator: torch.Generator) -> Tensor:
    """``(B, samples, H, 2)`` trajectories drawn from the per-step Gaussians ``params`` ``(B, H, 5)``.

    Each draw uses one standard-normal pair for the whole horizon (the steps' errors fully
    correlated, as a unimodal forecast's errors are in practice: a driver who is faster than
    predicted at 1 s is faster at 5 s), so the samples are plausible whole trajectories.
    """
    z = torch.randn(params.shape[0], samples, 1, 2, generator=generator, dtype=params.dtype)
    mu, sigma, rho = params[:, None, :, :2], params[:, None, :, 2:4], params[:, None, :, 4:5]
    ds = sigma[..., :1] * z[..., :1]
    dd = sigma[..., 1:2] * (rho * z[..., :1] + torch.sqrt(1.0 - rho**2) * z[..., 1:2])
    return mu + torch.cat([ds, dd], dim=-1)
