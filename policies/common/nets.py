"""Backbones shared by every policy: a FiLM residual MLP and Diffusion Policy's ConditionalUnet1D.

Both map ``(x [B, H, A], t [B], cond [B, n_obs_steps * obs_dim]) -> [B, H, A]`` and both can
hold ``num_experts`` independent copies of themselves in stacked weight tensors, so that VFP's
mixture-of-experts decoder runs all experts in one batched matmul / grouped convolution instead
of a Python loop over small networks. With ``num_experts == 1`` (DP, FP, FM) they are ordinary
networks. Calling conventions:

* ``net(x, t, cond)`` -> ``[B, H, A]`` when ``num_experts == 1``, else ``[K, B, H, A]`` (all
  experts on the same input, the MoE training pass);
* ``net(x, t, cond, expert=k)`` -> ``[B, H, A]`` from expert ``k`` only (touches only its weights);
* ``net.forward_routed(x, t, cond, expert_index)`` -> ``[B, H, A]``, sample ``b`` through expert
  ``expert_index[b]`` (inference with a per-sample argmax gate).

The time and observation encoders are shared between experts (computed once per call).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "ConditionalUnet1D",
    "ExpertBackbone",
    "FiLMResidualMLP",
    "Mish",
    "SinusoidalPosEmb",
    "build_backbone",
    "mish",
    "mlp",
]


def _tanh_softplus(x: Tensor) -> tuple[Tensor, Tensor]:
    """``(tanh(softplus(x)), e^x)`` from one ``exp``: with ``n = e^x (e^x + 2) = (1 + e^x)^2 -
    1``, ``tanh(log(1 + e^x)) = n / (n + 2)``. ``x`` is clamped at 20 for the exponential,
    where that ratio already rounds to exactly 1."""
    e = torch.exp(x.clamp(max=20.0))
    n = e + 2.0
    n.mul_(e)
    return n.div_(n + 2.0), e


class _ClosedFormMish(torch.autograd.Function):
    """Mish with its gradient from the values :func:`_tanh_softplus` kept."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        t, e = _tanh_softplus(x)
        ctx.save_for_backward(x, e, t)
        return x * t

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        x, e, t = ctx.saved_tensors
        # d/dx x tanh(sp(x)) = tanh(sp) + x (1 - tanh(sp)^2) sigmoid(x)
        sigmoid = e / (e + 1.0)
        d = torch.mul(t, t).neg_().add_(1.0).mul_(sigmoid).mul_(x).add_(t)
        return d.mul_(grad)


#: Below this many elements torch's own kernel is faster than the closed form's few ops.
CLOSED_FORM_MISH_MIN = 8192


def mish(x: Tensor) -> Tensor:
    """Mish, ``x * tanh(softplus(x))``, the activation of DP's networks. On the CPU, for
    tensors of at least ``CLOSED_FORM_MISH_MIN`` elements (training batches), it is computed in
    closed form - a few vectorised element-wise ops, where torch's CPU kernel goes through a
    much slower ``tanh`` - as accurate as ``F.mish``; otherwise ``F.mish``."""
    if x.device.type != "cpu" or x.numel() < CLOSED_FORM_MISH_MIN:
        return F.mish(x)
    if torch.is_grad_enabled() and x.requires_grad:
        return _ClosedFormMish.apply(x)
    return x * _tanh_softplus(x)[0]


class Mish(nn.Module):
    """:func:`mish` as a module, in place of ``nn.Mish``."""

    def forward(self, x: Tensor) -> Tensor:
        return mish(x)


class SinusoidalPosEmb(nn.Module):
    """Transformer-style sinusoidal embedding of a scalar time ``t [B] -> [B, dim]``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"time embedding dim must be even and >= 4, got {dim}")
        half = dim // 2
        freqs = torch.exp(torch.arange(half) * (-math.log(10000.0) / (half - 1)))
        # Not persistent: a pure function of ``dim``, so checkpoints need not carry it.
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        arg = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


def mlp(in_dim: int, hidden: int, out_dim: int, depth: int = 2) -> nn.Sequential:
    """A plain Mish MLP with ``depth`` hidden layers (encoders, priors, gates)."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), Mish()]
        d = hidden
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


# --------------------------------------------------------------------------------------------
# Expert-stacked layers. Weight tensors carry a leading expert dimension K; ``expert=None``
# runs every expert, ``expert=k`` a single one through a view of its weights (no copy).
# --------------------------------------------------------------------------------------------


class _ExpertLayer(nn.Module):
    """Marker base: every parameter of such a layer is split evenly between ``num_experts``."""

    num_experts: int


class ExpertLinear(_ExpertLayer):
    """``K`` independent affine maps; input ``[B, in]`` (shared) or ``[K, B, in]``."""

    def __init__(self, num_experts: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.num_experts = num_experts
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default initialisation
        self.weight = nn.Parameter(torch.empty(num_experts, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(num_experts, out_features))
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor, expert: int | None = None) -> Tensor:
        if expert is not None or self.num_experts == 1:
            k = 0 if expert is None else expert
            if x.dim() == 2:
                return torch.addmm(self.bias[k], x, self.weight[k])
            return torch.matmul(x, self.weight[k]) + self.bias[k]
        if x.dim() == 2:  # the same input for every expert
            x = x.unsqueeze(0).expand(self.num_experts, -1, -1)
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)


class ExpertConv1d(_ExpertLayer):
    """``K`` Conv1d layers as one grouped convolution over ``[B, K * C_in, L]``."""

    def __init__(
        self,
        num_experts: int,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        padding: int | None = None,
    ) -> None:
        super().__init__()
        self.num_experts, self.stride = num_experts, stride
        self.padding = kernel_size // 2 if padding is None else padding
        bound = 1.0 / math.sqrt(in_channels * kernel_size)
        self.weight = nn.Parameter(
            torch.empty(num_experts, out_channels, in_channels, kernel_size).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.empty(num_experts, out_channels).uniform_(-bound, bound))

    def forward(self, x: Tensor, expert: int | None = None) -> Tensor:
        if expert is not None:
            w, b, groups = self.weight[expert], self.bias[expert], 1
        else:
            w, b, groups = self.weight.flatten(0, 1), self.bias.flatten(), self.num_experts
        return F.conv1d(x, w, b, self.stride, self.padding, groups=groups)


class ExpertConvTranspose1d(_ExpertLayer):
    """``K`` ConvTranspose1d(4, stride 2, pad 1) upsamplers as one grouped transposed conv."""

    def __init__(self, num_experts: int, channels: int) -> None:
        super().__init__()
        self.num_experts = num_experts
        bound = 1.0 / math.sqrt(channels * 4)
        self.weight = nn.Parameter(
            torch.empty(num_experts, channels, channels, 4).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.empty(num_experts, channels).uniform_(-bound, bound))

    def forward(self, x: Tensor, expert: int | None = None) -> Tensor:
        if expert is not None:
            w, b, groups = self.weight[expert], self.bias[expert], 1
        else:
            w, b, groups = self.weight.flatten(0, 1), self.bias.flatten(), self.num_experts
        return F.conv_transpose1d(x, w, b, stride=2, padding=1, groups=groups)


class ExpertGroupNorm(_ExpertLayer):
    """GroupNorm per expert; the experts' channel blocks are contiguous, so it is one call."""

    def __init__(self, num_experts: int, num_groups: int, channels: int) -> None:
        super().__init__()
        if channels % num_groups:
            raise ValueError(f"{channels} channels are not divisible into {num_groups} groups")
        self.num_experts, self.num_groups = num_experts, num_groups
        self.weight = nn.Parameter(torch.ones(num_experts, channels))
        self.bias = nn.Parameter(torch.zeros(num_experts, channels))

    def forward(self, x: Tensor, expert: int | None = None) -> Tensor:
        if expert is not None:
            return F.group_norm(x, self.num_groups, self.weight[expert], self.bias[expert])
        groups = self.num_groups * self.num_experts
        return F.group_norm(x, groups, self.weight.flatten(), self.bias.flatten())


class ExpertBackbone(nn.Module):
    """Base for the backbones: expert routing and per-expert parameter counting."""

    num_experts: int

    def forward(
        self, x: Tensor, t: Tensor, cond: Tensor, expert: int | None = None
    ) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward_routed(self, x: Tensor, t: Tensor, cond: Tensor, expert_index: Tensor) -> Tensor:
        """Each sample through its own expert; one dense pass per expert actually chosen."""
        if self.num_experts == 1:
            return self(x, t, cond)
        if len(expert_index) == 1:  # batch 1: no unique() call
            return self(x, t, cond, expert=int(expert_index[0]))
        chosen = torch.unique(expert_index)
        if chosen.numel() == 1:
            return self(x, t, cond, expert=int(chosen))
        out = torch.empty_like(x)
        for k in chosen.tolist():
            rows = (expert_index == k).nonzero().squeeze(1)
            out[rows] = self(x[rows], t[rows], cond[rows], expert=k)
        return out

    @torch.no_grad()
    def copy_expert(self, src: int, dst: int, noise: float = 0.0) -> None:
        """Overwrite expert ``dst``'s weights with expert ``src``'s, each tensor plus normal
        noise of ``noise`` times its spread (the global torch RNG)."""
        for m in self.modules():
            if isinstance(m, _ExpertLayer):
                for w in m.parameters(recurse=False):
                    w[dst] = w[src] + noise * w[src].std() * torch.randn_like(w[src])

    def active_parameters(self) -> int:
        """Parameters one sample touches: shared encoders plus one expert's share."""
        expert_params = {
            id(p) for m in self.modules() if isinstance(m, _ExpertLayer) for p in m.parameters()
        }
        total = 0
        for p in self.parameters():
            total += p.numel() // self.num_experts if id(p) in expert_params else p.numel()
        return total


class FiLMResidualMLP(ExpertBackbone):
    """Residual MLP over the flattened action chunk, FiLM-conditioned on (time, observation).

    ``h = W_in vec(x)``; each of ``depth`` pre-norm blocks computes
    ``h += W_2 mish(FiLM_c(W_1 LN(h)))`` with ``FiLM_c(y) = (1 + scale(c)) * y + shift(c)``;
    the output is ``W_out mish(LN(h))`` reshaped to ``[H, A]``. ``c`` encodes the time step and
    the flattened observation history once and is shared by all experts. Several times cheaper
    per training step than a conv UNet of similar size on a CPU.

    Args:
        horizon, action_dim: chunk shape ``[H, A]``.
        cond_dim: size of the flattened observation history (plus any latent).
        width, depth: hidden size and number of residual blocks (per expert).
        time_embed_dim: sinusoidal time embedding size.
        cond_embed_dim: size of the shared condition vector ``c`` fed to every FiLM layer.
        num_experts: stacked independent copies (VFP's experts); 1 for an ordinary network.
    """

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        cond_dim: int,
        width: int = 256,
        depth: int = 4,
        time_embed_dim: int = 64,
        cond_embed_dim: int = 64,
        num_experts: int = 1,
    ) -> None:
        super().__init__()
        self.horizon, self.action_dim, self.width, self.depth = horizon, action_dim, width, depth
        self.num_experts = num_experts
        self.time_emb = SinusoidalPosEmb(time_embed_dim)
        self.cond_encoder = nn.Sequential(
            nn.Linear(time_embed_dim + cond_dim, 2 * cond_embed_dim),
            Mish(),
            nn.Linear(2 * cond_embed_dim, cond_embed_dim),
            Mish(),
        )
        flat = horizon * action_dim
        self.inp = ExpertLinear(num_experts, flat, width)
        # All blocks' FiLM parameters in one matmul: fewer small ops per call.
        self.film = ExpertLinear(num_experts, cond_embed_dim, depth * 2 * width)
        self.lin1 = nn.ModuleList(ExpertLinear(num_experts, width, width) for _ in range(depth))
        self.lin2 = nn.ModuleList(ExpertLinear(num_experts, width, width) for _ in range(depth))
        self.out = ExpertLinear(num_experts, width, flat)

    def forward(self, x: Tensor, t: Tensor, cond: Tensor, expert: int | None = None) -> Tensor:
        c = self.cond_encoder(torch.cat([self.time_emb(t), cond], dim=-1))
        out = self._trunk(x.flatten(1), c, expert)
        return out.unflatten(-1, (self.horizon, self.action_dim))

    def _trunk(self, flat: Tensor, c: Tensor, expert: int | None) -> Tensor:
        h = self.inp(flat, expert)
        film = self.film(c, expert).chunk(2 * self.depth, dim=-1)
        shape = (self.width,)
        for j in range(self.depth):
            y = self.lin1[j](F.layer_norm(h, shape), expert)
            y = mish(y * (1.0 + film[2 * j]) + film[2 * j + 1])
            h = h + self.lin2[j](y, expert)
        return self.out(mish(F.layer_norm(h, shape)), expert)

    def forward_routed(self, x: Tensor, t: Tensor, cond: Tensor, expert_index: Tensor) -> Tensor:
        """Each sample through its own expert in ONE batched pass: the samples are grouped by
        expert into a zero-padded ``[K, max group, ...]`` block and every layer is one ``bmm``
        (one pass per chosen expert costs a Python round trip per expert)."""
        if self.num_experts == 1 or len(expert_index) == 1:
            return super().forward_routed(x, t, cond, expert_index)
        k, batch = self.num_experts, len(x)
        c = self.cond_encoder(torch.cat([self.time_emb(t), cond], dim=-1))
        counts = torch.bincount(expert_index, minlength=k)
        order = torch.argsort(expert_index, stable=True)
        group = expert_index[order]
        slot = torch.arange(batch, device=x.device) - (torch.cumsum(counts, 0) - counts)[group]
        width = int(counts.max())
        flat = x.flatten(1)
        xg = flat.new_zeros(k, width, flat.shape[1])
        xg[group, slot] = flat[order]
        cg = c.new_zeros(k, width, c.shape[1])
        cg[group, slot] = c[order]
        out = self._trunk(xg, cg, None)  # [K, width, H * A]
        result = torch.empty_like(flat)
        result[order] = out[group, slot]
        return result.unflatten(-1, (self.horizon, self.action_dim))


class _Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish (DP's Conv1dBlock), per expert."""

    def __init__(self, k: int, c_in: int, c_out: int, kernel: int, n_groups: int) -> None:
        super().__init__()
        self.conv = ExpertConv1d(k, c_in, c_out, kernel)
        self.norm = ExpertGroupNorm(k, n_groups, c_out)

    def forward(self, x: Tensor, expert: int | None) -> Tensor:
        return mish(self.norm(self.conv(x, expert), expert))


class _CondResBlock1D(nn.Module):
    """DP's ConditionalResidualBlock1D: two conv blocks, FiLM (scale, bias) after the first."""

    def __init__(
        self, k: int, c_in: int, c_out: int, cond_dim: int, kernel: int, n_groups: int
    ) -> None:
        super().__init__()
        self.c_out = c_out
        self.block0 = _Conv1dBlock(k, c_in, c_out, kernel, n_groups)
        self.block1 = _Conv1dBlock(k, c_out, c_out, kernel, n_groups)
        self.film = ExpertLinear(k, cond_dim, 2 * c_out)
        self.residual = ExpertConv1d(k, c_in, c_out, 1) if c_in != c_out else None

    def forward(self, x: Tensor, cond: Tensor, expert: int | None) -> Tensor:
        out = self.block0(x, expert)
        e = self.film(cond, expert)  # [B, 2C] or [K, B, 2C]
        if e.dim() == 3:
            e = e.transpose(0, 1)  # [B, K, 2C]: expert-major channel blocks, like the convs
        e = e.reshape(x.shape[0], -1, 2, self.c_out)
        scale = e[:, :, 0].reshape(x.shape[0], -1, 1)
        shift = e[:, :, 1].reshape(x.shape[0], -1, 1)
        out = self.block1(scale * out + shift, expert)
        return out + (x if self.residual is None else self.residual(x, expert))


class ConditionalUnet1D(ExpertBackbone):
    """Diffusion Policy's 1-D temporal conv UNet with FiLM conditioning on (time, obs history).

    Structure as in the DP reference: a sinusoidal step embedding through a 2-layer MLP,
    concatenated with the flattened observation history as the global condition; per level two
    conditional residual blocks then a strided-conv downsample; two mid blocks; mirrored up path
    with skip connections and transposed-conv upsampling; a final conv block and 1x1 conv.
    Experts are stacked on the channel axis and run as grouped convolutions.

    Args:
        horizon, action_dim: chunk shape ``[H, A]``; ``H`` must be divisible by
            ``2 ** (len(down_dims) - 1)``.
        cond_dim: size of the flattened observation history (plus any latent).
        down_dims: channels per level, e.g. DP's ``(256, 512, 1024)``.
        kernel_size, n_groups: conv kernel and GroupNorm groups.
        time_embed_dim: DP's ``diffusion_step_embed_dim``.
        num_experts: stacked independent copies (VFP's experts).
    """

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        time_embed_dim: int = 128,
        num_experts: int = 1,
    ) -> None:
        super().__init__()
        if horizon % (2 ** (len(down_dims) - 1)):
            raise ValueError(
                f"horizon={horizon} must be divisible by 2**(len(unet_down_dims)-1)="
                f"{2 ** (len(down_dims) - 1)} for unet_down_dims={down_dims}"
            )
        k = self.num_experts = num_experts
        self.action_dim = action_dim
        self.time_encoder = nn.Sequential(
            SinusoidalPosEmb(time_embed_dim),
            nn.Linear(time_embed_dim, 4 * time_embed_dim),
            Mish(),
            nn.Linear(4 * time_embed_dim, time_embed_dim),
        )
        film_dim = time_embed_dim + cond_dim
        dims = [action_dim, *down_dims]
        levels = list(zip(dims[:-1], dims[1:], strict=True))

        def res(c_in: int, c_out: int) -> _CondResBlock1D:
            return _CondResBlock1D(k, c_in, c_out, film_dim, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            down = None if last else ExpertConv1d(k, c_out, c_out, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([res(c_in, c_out), res(c_out, c_out), down]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([res(mid, mid), res(mid, mid)])
        self.up = nn.ModuleList()
        # Every up level upsamples (as in the reference), undoing the len(levels) - 1 downsamples.
        for c_in, c_out in reversed(levels[1:]):
            up = ExpertConvTranspose1d(k, c_in)
            self.up.append(nn.ModuleList([res(2 * c_out, c_in), res(c_in, c_in), up]))
        self.final_block = _Conv1dBlock(k, down_dims[0], down_dims[0], kernel_size, n_groups)
        self.final_conv = ExpertConv1d(k, down_dims[0], action_dim, 1)

    def forward(self, x: Tensor, t: Tensor, cond: Tensor, expert: int | None = None) -> Tensor:
        batch = x.shape[0]
        n = 1 if expert is not None else self.num_experts  # experts in this pass
        c = mish(torch.cat([self.time_encoder(t), cond], dim=-1))
        h = x.transpose(1, 2)  # [B, A, H]
        if n > 1:
            h = h.repeat(1, n, 1)
        skips = []
        for res0, res1, down in self.down:
            h = res1(res0(h, c, expert), c, expert)
            skips.append(h)
            if down is not None:
                h = down(h, expert)
        for block in self.mid:
            h = block(h, c, expert)
        for res0, res1, up in self.up:
            skip = skips.pop()
            # Concatenate channels within each expert's block, not across experts.
            h = torch.cat([h.unflatten(1, (n, -1)), skip.unflatten(1, (n, -1))], dim=2)
            h = up(res1(res0(h.flatten(1, 2), c, expert), c, expert), expert)
        h = self.final_conv(self.final_block(h, expert), expert)  # [B, n * A, H]
        if n > 1:
            return h.reshape(batch, n, self.action_dim, -1).permute(1, 0, 3, 2)
        return h.transpose(1, 2)


def build_backbone(config, cond_dim: int, num_experts: int = 1) -> ExpertBackbone:
    """The backbone named by ``config.backbone`` with the config's size fields."""
    if config.backbone == "mlp":
        return FiLMResidualMLP(
            config.horizon,
            config.action_dim,
            cond_dim,
            width=config.mlp_width,
            depth=config.mlp_depth,
            time_embed_dim=config.time_embed_dim,
            cond_embed_dim=config.cond_embed_dim,
            num_experts=num_experts,
        )
    if config.backbone == "unet":
        return ConditionalUnet1D(
            config.horizon,
            config.action_dim,
            cond_dim,
            down_dims=tuple(config.unet_down_dims),
            kernel_size=config.unet_kernel_size,
            n_groups=config.unet_n_groups,
            time_embed_dim=config.time_embed_dim,
            num_experts=num_experts,
        )
    raise ValueError(f"backbone={config.backbone!r}; expected 'mlp' or 'unet'")
