"""The bivariate Gaussian per forecast step: its negative log-likelihood."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def bivariate_nll(params: Tensor, target: Tensor) -> Tensor:
    """Negative log-likelihood per step, ``(..., H)``, of ``target`` ``(..., H, 2)`` [m] under ``params``
    ``(..., H, 5)`` (mu_s, mu_d [m], sigma_s, sigma_d [m], rho); the leading shapes broadcast."""
    mu, sigma, rho = params[..., 0:2], params[..., 2:4], params[..., 4]
    z = (target - mu) / sigma
    one_minus = 1.0 - rho**2
    quad = (z[..., 0] ** 2 + z[..., 1] ** 2 - 2.0 * rho * z[..., 0] * z[..., 1]) / one_minus
    return (math.log(2.0 * math.pi) + torch.log(sigma[..., 0]) + torch.log(sigma[..., 1])
            + 0.5 * torch.log(one_minus) + 0.5 * quad)
