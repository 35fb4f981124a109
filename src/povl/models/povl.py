"""POVL: a transformer encoder-decoder that predicts 25 bivariate Gaussians from 2..15 observed steps."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from povl.models.config import ModelConfig

N_PARAMS = 5  # mu_s, mu_d, sigma_s, sigma_d, rho
MIN_SIGMA = 1e-3
MAX_RHO = 0.95


def sinusoidal_encoding(length: int, d_model: int) -> Tensor:
    """``(length, d_model)`` sinusoidal positional encoding."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    rate = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
    out = torch.zeros(length, d_model)
    out[:, 0::2] = torch.sin(position * rate)
    out[:, 1::2] = torch.cos(position * rate[: d_model // 2])
    return out


class POVL(nn.Module):
    """The POVL predictor.

    Inputs are raw features; normalisation statistics (of the training split) are buffers, so
    they travel with the weights. Outputs are per future step the parameters of a bivariate
    Gaussian over the displacement ``(ds, dd)`` [m] from the current position.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        self.register_buffer("feature_mean", torch.zeros(config.n_features))
        self.register_buffer("feature_std", torch.ones(config.n_features))
        self.register_buffer("target_scale", torch.ones(config.horizon, 2))
        self.register_buffer("obs_encoding", sinusoidal_encoding(config.max_observation, d))
        self.register_buffer("future_encoding", sinusoidal_encoding(config.horizon, d))
        self.input_projection = nn.Linear(config.n_features, d)
        self.encoder = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(d, config.n_heads, config.feed_forward, config.dropout, batch_first=True),
            config.encoder_layers,
            enable_nested_tensor=False,
        )
        self.decoder = nn.TransformerDecoder(
            nn.TransformerDecoderLayer(d, config.n_heads, config.feed_forward, config.dropout, batch_first=True),
            config.decoder_layers,
        )
        if config.decoder == "one_pass":
            self.queries = nn.Parameter(torch.randn(config.horizon, d) * 0.02)
        else:
            self.target_projection = nn.Linear(2, d)
            self.register_buffer("causal_mask", nn.Transformer.generate_square_subsequent_mask(config.horizon))
        self.head = nn.Linear(d, N_PARAMS)

    def set_normalisation(self, mean: Tensor, std: Tensor, target_scale: Tensor) -> None:
        """Store the training split's feature statistics and the per-step displacement scale."""
        self.feature_mean.copy_(mean)
        self.feature_std.copy_(std)
        self.target_scale.copy_(target_scale)

    def encode(self, observation: Tensor, padding_mask: Tensor) -> Tensor:
        """``(B, T, 28)`` features and ``(B, T)`` padding mask -> ``(B, T, d_model)`` memory."""
        x = (observation - self.feature_mean) / self.feature_std
        x = x.masked_fill(padding_mask[..., None], 0.0)
        x = self.input_projection(x) + self.obs_encoding
        return self.encoder(x, src_key_padding_mask=padding_mask)

    def _params(self, hidden: Tensor, steps: slice = slice(None)) -> Tensor:
        raw = self.head(hidden)
        scale = self.target_scale[steps]
        mu = raw[..., 0:2] * scale
        sigma = (nn.functional.softplus(raw[..., 2:4]) + MIN_SIGMA) * scale
        rho = torch.tanh(raw[..., 4:5]) * MAX_RHO
        return torch.cat([mu, sigma, rho], dim=-1)

    def forward(self, observation: Tensor, padding_mask: Tensor, future: Tensor | None = None) -> Tensor:
        """``(B, H, 5)`` Gaussian parameters (mu_s, mu_d [m], sigma_s, sigma_d [m], rho).

        With the autoregressive decoder, ``future`` ``(B, H, 2)`` [m] is the teacher-forcing
        input during training; without it the decoder feeds back its own means.
        """
        memory = self.encode(observation, padding_mask)
        batch = observation.shape[0]
        if self.config.decoder == "one_pass":
            queries = (self.queries + self.future_encoding).expand(batch, -1, -1)
            hidden = self.decoder(queries, memory, memory_key_padding_mask=padding_mask)
            return self._params(hidden)
        if future is not None:
            previous = torch.cat([torch.zeros_like(future[:, :1]), future[:, :-1]], dim=1) / self.target_scale
            tokens = self.target_projection(previous) + self.future_encoding
            hidden = self.decoder(tokens, memory, tgt_mask=self.causal_mask, tgt_is_causal=True,
                                  memory_key_padding_mask=padding_mask)
            return self._params(hidden)
        return self._generate(memory, padding_mask)

    def _generate(self, memory: Tensor, padding_mask: Tensor) -> Tensor:
        """Autoregressive decoding with a key/value cache.

        Under the causal mask a token's hidden states never change once computed, so each step runs
        only the newest token through the decoder layers: its self-attention reads the cached keys
        and values of the earlier tokens, its cross-attention the memory projected once.
        """
        horizon = self.config.horizon
        layers = list(self.decoder.layers)
        heads = self.config.n_heads
        cross = [_project_memory(layer.multihead_attn, memory, heads) for layer in layers]
        keys: list[list[Tensor]] = [[] for _ in layers]
        values: list[list[Tensor]] = [[] for _ in layers]
        key_mask = padding_mask[:, None, None, :]  # (B, 1, 1, T): True = ignore
        previous = torch.zeros(memory.shape[0], 1, 2, device=memory.device, dtype=memory.dtype)
        outputs = []
        for k in range(horizon):
            x = self.target_projection(previous / self.target_scale[k]) + self.future_encoding[k]
            for index, layer in enumerate(layers):
                x = _cached_decoder_layer(layer, x, keys[index], values[index], cross[index], key_mask, heads)
            if self.decoder.norm is not None:
                x = self.decoder.norm(x)
            step = self._params(x, slice(k, k + 1))
            outputs.append(step)
            previous = step[..., :2]
        return torch.cat(outputs, dim=1)


def _heads(x: Tensor, heads: int) -> Tensor:
    batch, length, width = x.shape
    return x.view(batch, length, heads, width // heads).transpose(1, 2)


def _project_memory(attention: nn.MultiheadAttention, memory: Tensor, heads: int) -> tuple[Tensor, Tensor]:
    d = attention.embed_dim
    w, b = attention.in_proj_weight, attention.in_proj_bias
    k = nn.functional.linear(memory, w[d : 2 * d], b[d : 2 * d])
    v = nn.functional.linear(memory, w[2 * d :], b[2 * d :])
    return _heads(k, heads), _heads(v, heads)


def _attend(attention: nn.MultiheadAttention, query: Tensor, k: Tensor, v: Tensor, heads: int,
            mask: Tensor | None) -> Tensor:
    d = attention.embed_dim
    q = _heads(nn.functional.linear(query, attention.in_proj_weight[:d], attention.in_proj_bias[:d]), heads)
    allowed = None if mask is None else ~mask
    out = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
    batch, _, length, head_dim = out.shape
    out = out.transpose(1, 2).reshape(batch, length, heads * head_dim)
    return attention.out_proj(out)


def _cached_decoder_layer(
    layer: nn.TransformerDecoderLayer, x: Tensor, keys: list[Tensor], values: list[Tensor],
    cross: tuple[Tensor, Tensor], key_mask: Tensor, heads: int,
) -> Tensor:
    """One post-norm ``nn.TransformerDecoderLayer`` step for the newest token ``x`` ``(B, 1, d)`` (eval mode)."""
    sa = layer.self_attn
    d = sa.embed_dim
    keys.append(_heads(nn.functional.linear(x, sa.in_proj_weight[d : 2 * d], sa.in_proj_bias[d : 2 * d]), heads))
    values.append(_heads(nn.functional.linear(x, sa.in_proj_weight[2 * d :], sa.in_proj_bias[2 * d :]), heads))
    k, v = torch.cat(keys, dim=2), torch.cat(values, dim=2)
    x = layer.norm1(x + _attend(sa, x, k, v, heads, None))
    x = layer.norm2(x + _attend(layer.multihead_attn, x, cross[0], cross[1], heads, key_mask))
    return layer.norm3(x + layer.linear2(layer.activation(layer.linear1(x))))


def bivariate_nll(params: Tensor, target: Tensor) -> Tensor:
    """Negative log-likelihood per step, ``(B, H)``, of ``target`` ``(B, H, 2)`` under ``params`` ``(B, H, 5)``."""
    mu, sigma, rho = params[..., 0:2], params[..., 2:4], params[..., 4]
    z = (target - mu) / sigma
    one_minus = 1.0 - rho**2
    quad = (z[..., 0] ** 2 + z[..., 1] ** 2 - 2.0 * rho * z[..., 0] * z[..., 1]) / one_minus
    return (math.log(2.0 * math.pi) + torch.log(sigma[..., 0]) + torch.log(sigma[..., 1])
            + 0.5 * torch.log(one_minus) + 0.5 * quad)
