"""VFP's latent priors: ``p_psi(z | s)``, the posterior family it pairs with, and the gate ``g(z)``.

A prior is a small module behind one interface (:class:`LatentPrior`), so VFP's prior is
replaceable without touching the policy's losses:

* sampling: :meth:`~LatentPrior.sample` (inference, ``z ~ p_psi(z | s)``) and
  :meth:`~LatentPrior.sample_relaxed` (a differentiable draw, for the OT term);
* the posterior ``q_phi(z | a, s)``, whose parameters are the encoder's output of size
  ``posterior_dim``: :meth:`~LatentPrior.posterior_sample` and :meth:`~LatentPrior.kl`, the
  ELBO's KL term (with a load-balance term on the latent's usage);
* :meth:`~LatentPrior.loss`: the prior's own training loss, where the KL does not train it;
* what the decoder sees of ``z``: :meth:`~LatentPrior.gate_logits` (the MoE gate) and
  :meth:`~LatentPrior.features` (``z`` as a vector for the decoder's condition).

Two priors: :class:`CategoricalPrior` (discrete codes, exact KL) and :class:`DiffusionPrior` (the
paper's continuous ``z`` with a few-step latent flow as ``p_psi``).
"""

from __future__ import annotations

import abc

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from policies.common.flow import TIME_SCALE
from policies.common.nets import Mish, SinusoidalPosEmb, mlp

__all__ = [
    "CategoricalPrior",
    "DiffusionPrior",
    "LatentFlowNet",
    "LatentPrior",
    "categorical_kl",
    "kl_to_uniform",
]


def categorical_kl(log_q: Tensor, log_p: Tensor, q: Tensor | None = None) -> Tensor:
    """Per-sample ``KL(q || p) = sum_k q_k (log q_k - log p_k)`` from log-probabilities ``[B, K]``
    (``q``: the caller's ``log_q.exp()``, where it has one)."""
    q = log_q.exp() if q is None else q
    return (q * (log_q - log_p)).sum(-1)


def kl_to_uniform(p: Tensor) -> Tensor:
    """``KL(p || uniform)`` of a probability vector (0 when every entry is used equally)."""
    p = p.clamp_min(1e-8)
    return (p * (p * p.numel()).log()).sum()


class LatentPrior(nn.Module, abc.ABC):
    """``p_psi(z | s)`` with its posterior family and gate; see the module docstring."""

    #: Size of the posterior encoder's output (the parameters of ``q_phi(z | a, s)``).
    posterior_dim: int
    #: Network evaluations of one :meth:`sample`.
    nfe: int

    @abc.abstractmethod
    def sample(self, s: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``z ~ p_psi(z | s)`` for inference."""

    @abc.abstractmethod
    def sample_relaxed(self, s: Tensor) -> Tensor:
        """A draw from ``p_psi(z | s)`` that gradients flow through (the OT term's path)."""

    @abc.abstractmethod
    def posterior_sample(self, q: Tensor) -> Tensor:
        """A differentiable ``z ~ q_phi(z | a, s)`` from the encoder's output ``q``."""

    @abc.abstractmethod
    def kl(self, q: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
        """The ELBO's KL term per sample ``[B]`` for the encoder's output ``q``, and a
        load-balancing term on the batch's latent usage (0 where the prior needs none)."""

    def loss(self, z: Tensor, s: Tensor) -> Tensor:
        """The prior's own loss on stop-gradient posterior samples ``z`` (0: the KL trains it)."""
        return z.new_zeros(())

    @abc.abstractmethod
    def gate_logits(self, z: Tensor) -> Tensor:
        """Gate logits ``[B, num_experts]`` of latents ``z``."""

    @abc.abstractmethod
    def features(self, z: Tensor) -> Tensor:
        """``z`` as a ``[B, latent_dim]`` vector for a decoder condition."""

    @abc.abstractmethod
    def posterior_mode(self, q: Tensor) -> Tensor:
        """The most likely latent under ``q_phi`` (the code index, or the mean)."""

    @abc.abstractmethod
    def posterior_params(self, q: Tensor, s: Tensor) -> dict[str, Tensor]:
        """Parameters of ``q_phi`` for diagnostics."""

    def as_latent(self, z: Tensor) -> Tensor:
        """A latent given by a caller, in this prior's dtype."""
        return z


class CategoricalPrior(LatentPrior):
    """``z`` is one of ``num_codes`` codes: ``p_psi(k | s)`` is one MLP forward and a draw.

    The posterior ``q_phi(k | a, s)`` is a softmax over codes, sampled with straight-through
    Gumbel-softmax; the KL is exact, ``KL(q_phi(k | a, s) || p_psi(k | s))``. Code ``k``'s gate
    logits are column ``k`` of ``gate``, so the gate of a code index is one lookup.
    """

    def __init__(
        self,
        cond_dim: int,
        num_codes: int,
        num_experts: int,
        width: int,
        latent_dim: int,
        embed: bool,
        code_temperature: float,
        prior_temperature: float,
    ) -> None:
        super().__init__()
        self.num_codes, self.posterior_dim, self.nfe = num_codes, num_codes, 1
        self.code_temperature, self.prior_temperature = code_temperature, prior_temperature
        self.net = mlp(cond_dim, width, num_codes)  # logits of p_psi(k | s)
        self.gate = nn.Linear(num_codes, num_experts, bias=False)
        self.embed = nn.Linear(num_codes, latent_dim, bias=False) if embed else None

    def one_hot(self, z: Tensor) -> Tensor:
        """Code indices as one-hot vectors (one-hot or relaxed codes pass through)."""
        if z.dtype in (torch.int32, torch.int64):
            return F.one_hot(z, self.num_codes).float()
        return z

    def logits(self, s: Tensor) -> Tensor:
        """The logits ``[B, num_codes]`` of ``p_psi(k | s)``."""
        return self.net(s)

    def sample(self, s: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """A code index ``[B]`` from ``softmax(logits / prior_temperature)``."""
        logits = self.logits(s)
        # Gumbel-max: an exact categorical draw in three elementwise ops (cheaper than
        # multinomial at batch 1, where VFP's latency is overhead-bound).
        u = torch.rand(logits.shape, generator=generator, device=logits.device)
        logits = logits / self.prior_temperature
        return (logits - (-u.clamp_min(1e-20).log()).log()).argmax(-1)

    def sample_relaxed(self, s: Tensor) -> Tensor:
        """A straight-through one-hot ``[B, num_codes]`` (Gumbel-softmax, ``code_temperature``)."""
        return F.gumbel_softmax(self.logits(s), tau=self.code_temperature, hard=True)

    def posterior_sample(self, q: Tensor) -> Tensor:
        return F.gumbel_softmax(q, tau=self.code_temperature, hard=True)

    def kl(self, q: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
        """Exact ``KL(q_phi(k | a, s) || p_psi(k | s))``, and ``KL(mean_batch q || uniform)``
        against code collapse."""
        log_q = q.log_softmax(-1)
        log_p = self.logits(s).log_softmax(-1)
        probs = log_q.exp()
        return categorical_kl(log_q, log_p, probs), kl_to_uniform(probs.mean(0))

    def gate_logits(self, z: Tensor) -> Tensor:
        if z.dtype in (torch.int32, torch.int64):
            return self.gate.weight.t()[z]
        return self.gate(z)

    def features(self, z: Tensor) -> Tensor:
        if self.embed is None:
            raise RuntimeError("this CategoricalPrior was built without a code embedding")
        return self.embed(self.one_hot(z))

    def posterior_mode(self, q: Tensor) -> Tensor:
        return q.argmax(-1)

    def posterior_params(self, q: Tensor, s: Tensor) -> dict[str, Tensor]:
        """``{"probs": q(k | a, s), "kl": KL(q || p_psi(k | s))}`` per sample."""
        return {"probs": q.log_softmax(-1).exp(), "kl": self.kl(q, s)[0]}


class LatentFlowNet(nn.Module):
    """Rectified flow over ``z`` with an MLP velocity, sampled in few Euler steps.

    The first layer is split into z, s and t parts so that sampling computes the observation
    features once and the step-time features for all steps in one call; each step then costs
    three small matmuls.
    """

    def __init__(self, latent_dim: int, cond_dim: int, width: int, steps: int) -> None:
        super().__init__()
        self.latent_dim, self.steps = latent_dim, steps
        self.time_emb = SinusoidalPosEmb(16)
        self.inp_z = nn.Linear(latent_dim, width)
        self.inp_s = nn.Linear(cond_dim, width, bias=False)
        self.inp_t = nn.Linear(16, width, bias=False)
        self.body = nn.Sequential(
            Mish(), nn.Linear(width, width), Mish(), nn.Linear(width, latent_dim)
        )

    def loss(self, z1: Tensor, s: Tensor) -> Tensor:
        """Flow-matching loss towards the samples ``z1``."""
        z0 = torch.randn_like(z1)
        t = torch.rand(len(z1), device=z1.device)
        z_t = z0 + t[:, None] * (z1 - z0)
        h = self.inp_s(s) + self.inp_t(self.time_emb(t * TIME_SCALE))
        return F.mse_loss(self.body(self.inp_z(z_t) + h), z1 - z0)

    def sample(self, s: Tensor, generator: torch.Generator | None = None) -> Tensor:
        z = torch.randn((len(s), self.latent_dim), generator=generator, device=s.device)
        grid = torch.arange(self.steps, device=s.device, dtype=torch.float32) / self.steps
        h_t = self.inp_t(self.time_emb(grid * TIME_SCALE))  # [steps, width]
        h_s = self.inp_s(s)
        for i in range(self.steps):
            z = z + self.body(self.inp_z(z) + h_s + h_t[i]) / self.steps
        return z


class DiffusionPrior(LatentPrior):
    """The paper's continuous prior: ``z in R^latent_dim``, ``p_psi(z | s)`` a latent flow.

    The posterior ``q_phi(z | a, s)`` is Gaussian (reparameterised; the encoder outputs mean and
    log-variance). ``KL(q || p_psi)`` cannot be evaluated, so the ELBO's
    ``KL(q || p_psi) = -H(q) + CE(q, p_psi)`` is replaced by two tractable terms: :meth:`kl`,
    ``KL(q_phi(z | a, s) || N(0, I))`` on the encoder, which pins the scale of ``z``, and
    :meth:`loss`, flow matching of ``p_psi`` on stop-gradient posterior samples (an LSGM-style
    surrogate of the cross-entropy that trains the prior only). The gate is a small MLP of ``z``.
    """

    def __init__(
        self, cond_dim: int, latent_dim: int, num_experts: int, width: int, steps: int
    ) -> None:
        super().__init__()
        self.posterior_dim, self.nfe = 2 * latent_dim, steps
        self.net = LatentFlowNet(latent_dim, cond_dim, width, steps)
        self.gate = mlp(latent_dim, 64, num_experts, depth=1)

    def sample(self, s: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """``z [B, latent_dim]`` by ``steps`` Euler steps of the latent flow."""
        return self.net.sample(s, generator)

    def sample_relaxed(self, s: Tensor) -> Tensor:
        return self.net.sample(s)

    def posterior_sample(self, q: Tensor) -> Tensor:
        mu, logvar = q.chunk(2, dim=-1)
        return mu + (0.5 * logvar).exp() * torch.randn_like(mu)

    def kl(self, q: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
        """``KL(q_phi(z | a, s) || N(0, I))`` (see the class docstring); no balance term."""
        mu, logvar = q.chunk(2, dim=-1)
        return 0.5 * (mu.square() + logvar.exp() - 1 - logvar).sum(-1), q.new_zeros(())

    def loss(self, z: Tensor, s: Tensor) -> Tensor:
        return self.net.loss(z, s)

    def gate_logits(self, z: Tensor) -> Tensor:
        return self.gate(z)

    def features(self, z: Tensor) -> Tensor:
        return z

    def posterior_mode(self, q: Tensor) -> Tensor:
        return q.chunk(2, dim=-1)[0]

    def posterior_params(self, q: Tensor, s: Tensor) -> dict[str, Tensor]:
        """``{"mu", "logvar"}`` of the Gaussian posterior."""
        mu, logvar = q.chunk(2, dim=-1)
        return {"mu": mu, "logvar": logvar}

    def as_latent(self, z: Tensor) -> Tensor:
        return z.float()
