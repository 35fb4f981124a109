"""Inference-only one-pass POVL: what does not depend on the input is computed once.

The one-pass decoder's input is the same for every sample, ``queries + future_encoding``
``(H, d_model)``. Its first layer's self-attention over those queries, the ``norm1`` output after
it and the query projection of its cross-attention are therefore constants; :class:`FastPOVL`
computes them when it is built and runs only the input-dependent rest: the encoder, the first
layer's cross-attention and feed-forward block, the later decoder layers and the head. That
skips about a quarter of the paper preset's multiply-adds (see :func:`multiply_adds`).

The layers are the trained model's own weights, in functional form (post-norm as
``nn.Transformer*Layer`` by default, no dropout, i.e. eval mode), so ``FastPOVL(model)(obs, mask)``
equals ``model.eval()(obs, mask)`` up to float rounding. ``dtype=torch.bfloat16`` runs the
transformer and the head in bfloat16 (AMX/AVX512_BF16 matrix units on recent x86 CPUs; the
attention softmax in float32); normalisation, the prior and the Gaussian parameters stay float32.
The module exports to ONNX (:mod:`povl.models.export`).
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from povl.errors import PovlInputError
from povl.features.config import N_PAPER_FEATURES
from povl.models.config import ModelConfig
from povl.models.mixture import moment_match
from povl.models.povl import POVL, evidence


class _Cast(nn.Module):
    """Run ``inner`` in ``dtype``; the output is cast to ``out_dtype`` (``None``: left as it is)."""

    def __init__(self, inner: nn.Module, dtype: torch.dtype, out_dtype: torch.dtype | None = None) -> None:
        super().__init__()
        self.inner = inner.to(dtype)
        self.dtype, self.out_dtype = dtype, out_dtype

    def forward(self, x: Tensor) -> Tensor:
        out = self.inner(x.to(self.dtype))
        return out if self.out_dtype is None else out.to(self.out_dtype)


def _linear(weight: Tensor, bias: Tensor) -> nn.Linear:
    """An ``nn.Linear`` holding copies of ``weight`` ``(out, in)`` and ``bias`` ``(out,)``."""
    layer = nn.Linear(weight.shape[1], weight.shape[0])
    with torch.no_grad():
        layer.weight.copy_(weight)
        layer.bias.copy_(bias)
    return layer


def _split_heads(x: Tensor, heads: int, parts: int = 1) -> list[Tensor]:
    """``(B, L, parts * d)`` -> ``parts`` tensors ``(B, heads, L, d / heads)``."""
    batch, length, width = x.shape
    return [part.reshape(batch, length, heads, width // (parts * heads)).transpose(1, 2)
            for part in x.chunk(parts, dim=-1)]


def _merge_heads(x: Tensor) -> Tensor:
    """``(B, heads, L, e)`` -> ``(B, L, heads * e)``."""
    batch, heads, length, width = x.shape
    return x.transpose(1, 2).reshape(batch, length, heads * width)


def _attend(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None) -> Tensor:
    """Scaled dot-product attention ``(B, heads, L, e)`` of ``q`` over ``k``, ``v`` ``(B, heads, S, e)``.

    ``bias`` ``(B, 1, 1, S)`` float32 is added to the scores (``-inf`` for ignored keys). The softmax
    runs in float32 and by hand: PyTorch's CPU softmax is slow over a last axis of 15.
    """
    scores = torch.matmul(q, k.transpose(-1, -2)).float() * q.shape[-1] ** -0.5
    if bias is not None:
        scores = scores + bias
    weights = (scores - scores.amax(-1, keepdim=True)).exp()
    weights = weights / weights.sum(-1, keepdim=True)
    return torch.matmul(weights.to(v.dtype), v)


class _SelfAttention(nn.Module):
    """``nn.MultiheadAttention`` (batch first) as self-attention, its projections as plain linear layers."""

    def __init__(self, attention: nn.MultiheadAttention) -> None:
        super().__init__()
        self.heads = attention.num_heads
        self.qkv = _linear(attention.in_proj_weight, attention.in_proj_bias)
        self.out = _linear(attention.out_proj.weight, attention.out_proj.bias)

    def forward(self, x: Tensor, bias: Tensor | None) -> Tensor:
        """``(B, L, d)`` -> ``(B, L, d)``; ``bias`` as in :func:`_attend`."""
        q, k, v = _split_heads(self.qkv(x), self.heads, 3)
        return self.out(_merge_heads(_attend(q, k, v, bias)))


class _CrossAttention(nn.Module):
    """``nn.MultiheadAttention`` (batch first) over an encoder memory, queries projected separately."""

    def __init__(self, attention: nn.MultiheadAttention) -> None:
        super().__init__()
        d = attention.embed_dim
        self.heads = attention.num_heads
        weight, bias = attention.in_proj_weight, attention.in_proj_bias
        self.query = _linear(weight[:d], bias[:d])
        self.key_value = _linear(weight[d:], bias[d:])
        self.out = _linear(attention.out_proj.weight, attention.out_proj.bias)

    def project_query(self, x: Tensor) -> Tensor:
        """``(B, L, d)`` -> ``(B, heads, L, d / heads)``."""
        return _split_heads(self.query(x), self.heads)[0]

    def forward(self, query: Tensor, memory: Tensor, bias: Tensor) -> Tensor:
        """Projected queries ``(B, heads, L, e)`` over ``memory`` ``(B, T, d)`` -> ``(B, L, d)``."""
        k, v = _split_heads(self.key_value(memory), self.heads, 2)
        return self.out(_merge_heads(_attend(query, k, v, bias)))


class _EncoderLayer(nn.Module):
    """A post-norm ``nn.TransformerEncoderLayer`` in eval mode (no dropout)."""

    def __init__(self, layer: nn.TransformerEncoderLayer) -> None:
        super().__init__()
        self.attention = _SelfAttention(layer.self_attn)
        self.norm1, self.norm2 = copy.deepcopy(layer.norm1), copy.deepcopy(layer.norm2)
        self.linear1, self.linear2 = copy.deepcopy(layer.linear1), copy.deepcopy(layer.linear2)
        self.activation = layer.activation

    def forward(self, x: Tensor, bias: Tensor) -> Tensor:
        """``(B, T, d)`` -> ``(B, T, d)``; ``bias`` ``(B, 1, 1, T)`` masks padded steps."""
        x = self.norm1(x + self.attention(x, bias))
        return self.norm2(x + self.linear2(self.activation(self.linear1(x))))


class _DecoderLayer(nn.Module):
    """A post-norm ``nn.TransformerDecoderLayer`` in eval mode (no dropout, no target mask)."""

    def __init__(self, layer: nn.TransformerDecoderLayer) -> None:
        super().__init__()
        self.self_attention = _SelfAttention(layer.self_attn)
        self.cross_attention = _CrossAttention(layer.multihead_attn)
        self.norm1, self.norm2 = copy.deepcopy(layer.norm1), copy.deepcopy(layer.norm2)
        self.norm3 = copy.deepcopy(layer.norm3)
        self.linear1, self.linear2 = copy.deepcopy(layer.linear1), copy.deepcopy(layer.linear2)
        self.activation = layer.activation

    def attend_self(self, x: Tensor) -> Tensor:
        """The self-attention block: ``norm1(x + self_attn(x))``, ``(B, H, d)``."""
        return self.norm1(x + self.self_attention(x, None))

    def attend_memory(self, x: Tensor, query: Tensor, memory: Tensor, bias: Tensor) -> Tensor:
        """The rest of the layer from the self-attention block's output ``x`` ``(B, H, d)`` and its
        projected queries ``(B, heads, H, e)``: cross-attention and feed-forward block."""
        x = self.norm2(x + self.cross_attention(query, memory, bias))
        return self.norm3(x + self.linear2(self.activation(self.linear1(x))))

    def forward(self, x: Tensor, memory: Tensor, bias: Tensor) -> Tensor:
        """``(B, H, d)`` over ``memory`` ``(B, T, d)`` -> ``(B, H, d)``."""
        x = self.attend_self(x)
        return self.attend_memory(x, self.cross_attention.project_query(x), memory, bias)


class FastPOVL(nn.Module):
    """A trained one-pass :class:`POVL` for inference, its input-independent decoder part precomputed.

    Args:
        model: the trained network (it is copied, not changed).
        dtype: compute type of the transformer and the head (``torch.float32`` or ``torch.bfloat16``).

    ``forward(observation (B, T, 38) float32, padding_mask (B, T) bool) -> (B, H, 5)`` float32, as
    :meth:`POVL.forward` in eval mode.
    """

    def __init__(self, model: POVL, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        if model.config.decoder != "one_pass":
            raise PovlInputError(f"FastPOVL needs the one-pass decoder, the model has {model.config.decoder!r}")
        if dtype not in (torch.float32, torch.bfloat16):
            raise PovlInputError(f"FastPOVL computes in float32 or bfloat16, not {dtype}")
        net = copy.deepcopy(model).eval().requires_grad_(False)
        self.config: ModelConfig = net.config
        self.dtype = dtype
        self.encoder = nn.ModuleList(_EncoderLayer(layer) for layer in net.encoder.layers).to(dtype)
        self.decoder = nn.ModuleList(_DecoderLayer(layer) for layer in net.decoder.layers).to(dtype)
        self.decoder_norm = None if net.decoder.norm is None else copy.deepcopy(net.decoder.norm).to(dtype)
        with torch.no_grad():
            first = _DecoderLayer(net.decoder.layers[0])
            hidden = first.attend_self((net.queries + net.future_encoding)[None])
            query = first.cross_attention.project_query(hidden)
        self.register_buffer("first_hidden", hidden.to(dtype))  # (1, H, d): norm1 output of decoder layer 1
        self.register_buffer("first_query", query.to(dtype))  # (1, heads, H, e): its cross-attention queries
        self.register_buffer("obs_encoding", net.obs_encoding.to(dtype))
        net.input_projection = _Cast(net.input_projection, dtype)
        if self.config.state_to_head:
            net.state_projection = _Cast(net.state_projection, dtype)
        net.head = _Cast(net.head, dtype, torch.float32)
        net.encoder = net.decoder = None  # replaced by the layers above
        self.net = net

    def encode(self, x: Tensor, bias: Tensor) -> Tensor:
        """``(B, T, n_inputs)`` normalised features -> ``(B, T, d_model)`` memory; ``bias`` ``(B, 1, 1, T)``."""
        h = self.net.input_projection(x) + self.obs_encoding
        for layer in self.encoder:
            h = layer(h, bias)
        return h

    def decode(self, memory: Tensor, bias: Tensor) -> Tensor:
        """``(B, T, d_model)`` memory -> ``(B, H, d_model)`` decoder output."""
        batch = memory.shape[0]
        first, *rest = self.decoder
        x = first.attend_memory(self.first_hidden, self.first_query.expand(batch, -1, -1, -1), memory, bias)
        for layer in rest:
            x = layer(x, memory, bias)
        return x if self.decoder_norm is None else self.decoder_norm(x)

    def forward(self, observation: Tensor, padding_mask: Tensor) -> Tensor:
        """``(B, H, 5)`` Gaussian parameters (mu_s, mu_d [m], sigma_s, sigma_d [m], rho), float32."""
        return self.forecast_and_modes(observation, padding_mask)[0]

    def forecast_and_modes(self, observation: Tensor, padding_mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """As :meth:`POVL.forecast_and_modes`: the forecast ``(B, H, 5)``, the modes ``(B, K, H, 5)`` and
        their log-probabilities ``(B, K)``, float32."""
        net = self.net
        x = net.normalise(observation, padding_mask)
        bias = padding_bias(padding_mask)
        memory = self.encode(x, bias)
        hidden = self.decode(memory, bias)
        state = net.state_projection(x[:, -1]) if self.config.state_to_head else None
        params = net._params(hidden, state, net.prior(observation))
        if self.config.modes > 1:  # the mixture's moment-matched Gaussian, as POVL.forward
            log_prob = net._log_prob(memory.float(), None if state is None else state.float())
            modes, params = params, moment_match(params, log_prob)
        else:
            modes, log_prob = params[:, None], params.new_zeros(params.shape[0], 1)
        return net.guard(params, observation, evidence(x, memory.float())), modes, log_prob


def padding_bias(padding_mask: Tensor) -> Tensor:
    """``(B, 1, 1, T)`` float32 attention bias: 0 for observed steps, ``-inf`` for padding ``(B, T)`` True.

    Every sample observes its current (last) step, so no row of scores is ``-inf`` throughout.
    """
    zeros = torch.zeros(padding_mask.shape, dtype=torch.float32, device=padding_mask.device)
    return zeros.masked_fill(padding_mask, float("-inf"))[:, None, None, :]


def multiply_adds(config: ModelConfig, batch: int, precomputed: bool = False) -> int:
    """Multiply-adds of one one-pass forward pass over ``batch`` samples (matrix products only).

    Counts the linear layers and the attention products (``Q K^T`` and ``P V``); element-wise work,
    softmax and layer norms are left out. ``precomputed``: without the first decoder layer's
    input-independent part (:class:`FastPOVL`).
    """
    d, f, t, h = config.d_model, config.feed_forward, config.max_observation, config.horizon
    n_in = config.n_features if config.existence_flags else N_PAPER_FEATURES
    encoder = t * (4 * d * d + 2 * d * f) + 2 * t * t * d
    self_attention = h * 4 * d * d + 2 * h * h * d
    cross = h * 2 * d * d + t * 2 * d * d + 2 * h * t * d
    decoder_layer = self_attention + cross + h * 2 * d * f
    outputs = 5 * config.modes
    head = h * (d * d + outputs * d) + d * n_in if config.state_to_head else h * outputs * d
    total = t * n_in * d + config.encoder_layers * encoder + config.decoder_layers * decoder_layer + head
    if config.modes > 1:
        total += d * config.modes  # the mode probabilities
    if precomputed:
        total -= self_attention + h * d * d
    return batch * total
