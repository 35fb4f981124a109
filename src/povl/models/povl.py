"""POVL: a transformer encoder-decoder that predicts 25 bivariate Gaussians from 2..15 observed steps.

Relative to the paper (which regresses the whole displacement), the mean is by default a kinematic
prior plus a learned residual: ``mu_k = v * t_k + r_k * scale_k``, with ``v = (v_s, v_d)`` the last
observed velocity in the path's frame, ``t_k = k * step_s`` and ``scale_k`` the root-mean-square
of the residual over the prior on the training split; ``sigma_k`` is scaled the same way. The
head's mean outputs start at zero, so an untrained model predicts exactly the prior (constant
velocity). Ghost surrounding vehicles enter as zeros beside existence flags, and the current
step's features reach the head directly. Each is a :class:`ModelConfig` switch, so the paper's
model is one configuration away (``prior="none"``, ``existence_flags=False``, ``state_to_head=False``).

With ``modes`` K > 1 the head outputs K whole-trajectory modes per sample from the same decoder
states (:mod:`povl.models.mixture`), and a linear layer on the encoder's current-step state gives
their probabilities; :meth:`POVL.forward_modes` returns them, :meth:`POVL.forward` the
moment-matched single Gaussian per step, so every unimodal consumer works unchanged. The
autoregressive decoder then feeds back the mixture's mean. K = 1 is the unimodal model exactly.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from povl.features.config import EXISTS_COLUMNS, N_PAPER_FEATURES
from povl.models.config import ModelConfig
from povl.models.guard import EvidenceGuard, constant_velocity_prior
from povl.models.mixture import moment_match

N_PARAMS = 5  # mu_s, mu_d, sigma_s, sigma_d, rho
MIN_SIGMA = 1e-3
MAX_RHO = 0.95
FIRST_SV, LAST_SV = 5, 5 + 2 * len(EXISTS_COLUMNS)  # the surrounding vehicles' (ds, dd) columns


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
        self.n_inputs = config.n_features if config.existence_flags else N_PAPER_FEATURES
        self.register_buffer("feature_mean", torch.zeros(self.n_inputs))
        self.register_buffer("feature_std", torch.ones(self.n_inputs))
        self.register_buffer("target_scale", torch.ones(config.horizon, 2))
        # per-step calibration fitted on the validation split after training (identity while
        # training): covariance -> factor^2 * covariance + (floor * scale)^2 on each axis
        self.register_buffer("sigma_calibration", torch.ones(config.horizon))
        self.register_buffer("sigma_floor", torch.zeros(config.horizon))
        self.register_buffer("prior_time", config.step_s * torch.arange(1, config.horizon + 1, dtype=torch.float32))
        self.register_buffer("obs_encoding", sinusoidal_encoding(config.max_observation, d))
        self.register_buffer("future_encoding", sinusoidal_encoding(config.horizon, d))
        self.input_projection = nn.Linear(self.n_inputs, d)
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
        outputs = N_PARAMS * config.modes
        if config.state_to_head:
            self.state_projection = nn.Linear(self.n_inputs, d)
            self.head: nn.Module = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, outputs))
        else:
            self.head = nn.Linear(d, outputs)
        if config.prior != "none":
            last = self.head[-1] if isinstance(self.head, nn.Sequential) else self.head
            means = torch.arange(outputs).remainder(N_PARAMS) < 2
            with torch.no_grad():
                last.bias[means] = 0.0
                if config.modes == 1:  # the mean starts as the prior exactly
                    last.weight[means] = 0.0
                else:  # small distinct residuals: identical modes would never part (one winner takes all)
                    last.weight[means] *= 0.1
        if config.modes > 1:
            self.mode_logits = nn.Linear(d, config.modes)
            with torch.no_grad():  # equal probabilities at the start
                self.mode_logits.weight.zero_()
                self.mode_logits.bias.zero_()
        # fitted after training (povl.train.guard); an unfitted guard leaves the forecast unchanged
        self.guard = EvidenceGuard(self.n_inputs, d, config.horizon, config.step_s)

    def set_normalisation(self, mean: Tensor, std: Tensor, target_scale: Tensor) -> None:
        """Store the training split's feature statistics ``(n_inputs,)`` and the per-step scale
        ``(H, 2)`` [m] of what the head regresses (the residual over the prior, or the displacement)."""
        self.feature_mean.copy_(mean[: self.n_inputs])
        self.feature_std.copy_(std[: self.n_inputs])
        self.target_scale.copy_(target_scale)

    def prior(self, observation: Tensor) -> Tensor:
        """``(B, H, 2)`` [m]: constant velocity from the last observed step (zeros with ``prior="none"``)."""
        if self.config.prior == "none":
            return observation.new_zeros(observation.shape[0], self.config.horizon, 2)
        return constant_velocity_prior(observation, self.prior_time)

    def normalise(self, observation: Tensor, padding_mask: Tensor) -> Tensor:
        """``(B, T, n_features)`` raw -> ``(B, T, n_inputs)`` normalised features, zero where padded.

        With existence flags, a ghost's ``(ds, dd)`` becomes 0 (the real vehicles' mean).
        """
        x = observation[..., : self.n_inputs]
        x = (x - self.feature_mean) / self.feature_std
        if self.config.existence_flags:
            gate = observation[..., list(EXISTS_COLUMNS)].repeat_interleave(2, dim=-1)
            x = torch.cat([x[..., :FIRST_SV], x[..., FIRST_SV:LAST_SV] * gate, x[..., LAST_SV:]], dim=-1)
        return x.masked_fill(padding_mask[..., None], 0.0)

    def encode(self, x: Tensor, padding_mask: Tensor) -> Tensor:
        """``(B, T, n_inputs)`` normalised features and ``(B, T)`` padding mask -> ``(B, T, d_model)`` memory."""
        return self.encoder(self.input_projection(x) + self.obs_encoding, src_key_padding_mask=padding_mask)

    def _params(self, hidden: Tensor, state: Tensor | None, prior: Tensor, steps: slice = slice(None)) -> Tensor:
        """``(B, S, 5)`` for the decoder's ``hidden`` ``(B, S, d)`` at ``steps``; ``(B, K, S, 5)`` with K > 1 modes."""
        if state is not None:
            hidden = hidden + state[:, None, :]
        raw = self.head(hidden)
        scale, prior = self.target_scale[steps], prior[:, steps]
        factor, floor = self.sigma_calibration[steps, None], self.sigma_floor[steps, None] * scale
        if self.config.modes > 1:  # (B, S, K * 5) -> (B, K, S, 5)
            raw = raw.unflatten(-1, (self.config.modes, N_PARAMS)).transpose(1, 2)
            prior = prior[:, None]
        mu = prior + raw[..., 0:2] * scale
        sigma = (nn.functional.softplus(raw[..., 2:4]) + MIN_SIGMA) * scale
        rho = torch.tanh(raw[..., 4:5]) * MAX_RHO
        sigma, rho = calibrate(sigma, rho, factor, floor)
        return torch.cat([mu, sigma, rho], dim=-1)

    def _log_prob(self, memory: Tensor, state: Tensor | None) -> Tensor:
        """``(B, K)`` the modes' log-probabilities from the encoder's current-step state."""
        pooled = memory[:, -1] if state is None else memory[:, -1] + state
        return torch.log_softmax(self.mode_logits(pooled), dim=-1)

    def reset_calibration(self) -> None:
        """The identity calibration (training runs without one)."""
        self.sigma_calibration.fill_(1.0)
        self.sigma_floor.fill_(0.0)

    def forward(self, observation: Tensor, padding_mask: Tensor, future: Tensor | None = None) -> Tensor:
        """``(B, H, 5)`` Gaussian parameters (mu_s, mu_d [m], sigma_s, sigma_d [m], rho); with K > 1 modes
        the mixture's moment-matched Gaussian per step.

        With the autoregressive decoder, ``future`` ``(B, H, 2)`` [m] is the teacher-forcing
        input during training; without it the decoder feeds back its own means. The evidence
        guard (:mod:`povl.models.guard`) acts on the output once it is fitted.
        """
        x = self.normalise(observation, padding_mask)
        memory = self.encode(x, padding_mask)
        params, log_prob = self._decode(observation, x, memory, padding_mask, future)
        if log_prob is not None:
            params = moment_match(params, log_prob)
        return self.guard(params, observation, evidence(x, memory))

    def forward_modes(self, observation: Tensor, padding_mask: Tensor, future: Tensor | None = None
                      ) -> tuple[Tensor, Tensor]:
        """The modes ``(B, K, H, 5)`` and their log-probabilities ``(B, K)`` (K = 1: the forecast and 0),
        before the evidence guard (which acts on the moment-matched forecast of :meth:`forward`)."""
        x = self.normalise(observation, padding_mask)
        memory = self.encode(x, padding_mask)
        params, log_prob = self._decode(observation, x, memory, padding_mask, future)
        if log_prob is None:
            return params[:, None], params.new_zeros(params.shape[0], 1)
        return params, log_prob

    def forecast_and_modes(self, observation: Tensor, padding_mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`forward`'s forecast ``(B, H, 5)`` and :meth:`forward_modes`' modes ``(B, K, H, 5)`` and
        log-probabilities ``(B, K)`` from one encoder and decoder pass (inference: no teacher forcing)."""
        x = self.normalise(observation, padding_mask)
        memory = self.encode(x, padding_mask)
        params, log_prob = self._decode(observation, x, memory, padding_mask, None)
        if log_prob is None:
            modes, log_prob = params[:, None], params.new_zeros(params.shape[0], 1)
        else:
            modes, params = params, moment_match(params, log_prob)
        return self.guard(params, observation, evidence(x, memory)), modes, log_prob

    def _decode(self, observation: Tensor, x: Tensor, memory: Tensor, padding_mask: Tensor, future: Tensor | None
                ) -> tuple[Tensor, Tensor | None]:
        """The head's parameters (``(B, H, 5)``, or ``(B, K, H, 5)`` with their ``(B, K)`` log-probabilities)."""
        state = self.state_projection(x[:, -1]) if self.config.state_to_head else None
        log_prob = self._log_prob(memory, state) if self.config.modes > 1 else None
        prior = self.prior(observation)
        batch = observation.shape[0]
        if self.config.decoder == "one_pass":
            queries = (self.queries + self.future_encoding).expand(batch, -1, -1)
            hidden = self.decoder(queries, memory, memory_key_padding_mask=padding_mask)
            return self._params(hidden, state, prior), log_prob
        if future is not None:  # teacher forcing: the previous steps' true residuals, scaled
            residual = (future - prior) / self.target_scale
            previous = torch.cat([torch.zeros_like(residual[:, :1]), residual[:, :-1]], dim=1)
            tokens = self.target_projection(previous) + self.future_encoding
            hidden = self.decoder(tokens, memory, tgt_mask=self.causal_mask, tgt_is_causal=True,
                                  memory_key_padding_mask=padding_mask)
            return self._params(hidden, state, prior), log_prob
        return self._generate(memory, padding_mask, state, prior, log_prob), log_prob

    def _generate(self, memory: Tensor, padding_mask: Tensor, state: Tensor | None, prior: Tensor,
                  log_prob: Tensor | None = None) -> Tensor:
        """Autoregressive decoding with a key/value cache (with K > 1 modes, ``log_prob`` ``(B, K)``
        weighs the modes' means into the mean fed back).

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
            x = self.target_projection(previous) + self.future_encoding[k]
            for index, layer in enumerate(layers):
                x = _cached_decoder_layer(layer, x, keys[index], values[index], cross[index], key_mask, heads)
            if self.decoder.norm is not None:
                x = self.decoder.norm(x)
            step = self._params(x, state, prior, slice(k, k + 1))
            outputs.append(step)
            mean = step[..., :2] if log_prob is None else (log_prob.exp()[..., None, None] * step[..., :2]).sum(dim=1)
            previous = (mean - prior[:, k : k + 1]) / self.target_scale[k]
        return torch.cat(outputs, dim=-2)


def evidence(x: Tensor, memory: Tensor) -> Tensor:
    """``(B, n_inputs + d_model)``: the current step's normalised inputs ``x[:, -1]`` beside its
    encoder state ``memory[:, -1]``, what the evidence guard measures foreignness on."""
    return torch.cat([x[:, -1], memory[:, -1]], dim=-1)


def calibrate(sigma: Tensor, rho: Tensor, factor: Tensor, floor: Tensor) -> tuple[Tensor, Tensor]:
    """Covariance ``factor^2 * C + diag(floor^2)``: its standard deviations and correlation.

    ``sigma`` ``(..., 2)`` [m], ``rho`` ``(..., 1)``; ``factor`` and ``floor`` [m] broadcast to
    ``sigma``. Factor 1 and floor 0 return ``sigma`` and ``rho`` unchanged.
    """
    scaled = sigma * factor
    widened = torch.sqrt(scaled**2 + floor**2)
    return widened, rho * (scaled[..., :1] * scaled[..., 1:2]) / (widened[..., :1] * widened[..., 1:2])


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
