"""Variational Flow-Matching Policy (VFP, paper section 4): latent mode, MoE flow decoder, K-OT.

Pipeline (paper Fig. 1A): a prior ``p_psi(z | s)`` proposes a latent mode ``z``; a gate ``g(z)``
weights ``K`` flow experts ``v_i(a_t, t, s)``; at inference the argmax-gate expert takes ONE
Euler step from ``a_0 ~ N(0, I)``. In training a posterior ``q_phi(z | a, s)`` supplies ``z``.

Two priors, chosen by ``prior`` (the DESIGN prototypes found the discrete one best on Avoiding):

* ``"categorical"``: ``z`` is one of ``num_codes`` codes. ``q_phi(k | a, s)`` is a softmax over
  codes sampled with straight-through Gumbel-softmax; ``p_psi(k | s)`` is one MLP forward and a
  categorical draw; each code owns a row of gate logits. The KL term is exact:
  ``KL(q_phi(k | a, s) || p_psi(k | s))``, trained into both ``q`` and ``p``.
* ``"diffusion"``: ``z in R^latent_dim``, ``q_phi`` Gaussian (reparameterised). The prior is a
  small conditional flow model over ``z`` (rectified flow, ``prior_steps`` Euler steps with the
  observation/time features computed once). Its KL cannot be evaluated, so the ELBO's
  ``KL(q || p_psi) = -H(q) + CE(q, p_psi)`` is replaced by two tractable terms: (1)
  ``kl_weight * KL(q_phi(z | a, s) || N(0, I))`` on the encoder, which pins the scale of ``z``
  (DESIGN: letting the prior's loss shape the encoder with an unpinned scale collapsed ``z``),
  and (2) a flow-matching loss for ``p_psi`` on stop-gradient posterior samples, an LSGM-style
  surrogate of the cross-entropy term that trains the prior only (two-stage-like learned prior).

Training assigns chunks to experts in one of two ways (``assignment``). ``"best"`` (default,
categorical prior): a hard EM step - the expert with the lowest velocity error takes the chunk,
the posterior learns to predict that expert and the prior learns the posterior (see the field's
docstring; this made the experts follow the demos' decisions on Avoiding, where ``"gate"`` did
not). ``"gate"``: the loss below, with the gate of a posterior sample routing the chunk.

Each expert outputs the clean chunk (``prediction="sample"``, default): ``f_i(a_t, t, s)``,
whose velocity is ``(f_i - a_t) / (1 - t)``, so the one Euler step from ``t = 0`` lands on
``f_i(a_0, 0, s)``, and its errors are on the chunk, ``||f_i - a_1||^2`` (the velocity error of
the equations below weighted by ``(1 - t)^2``); with ``"velocity"`` the network outputs ``v_i``
and the errors are those of the paper's equations below.
The E step of ``"best"`` compares each expert's one-step chunk from the noise mean ``a_0 = 0``
with the demonstrated chunk, so which expert takes a chunk does not depend on the noise draw.

Loss with ``assignment="gate"`` (``L_total``, paper eq. "OT loss")::

    L = L_MoE + kl_weight * KL + L_prior + balance_weight * L_balance + ot_weight * OT
    L_MoE = E sum_i g_i(z) ||v_i(a_t, t, s) - (a_1 - a_0)||^2      (paper eq. L_MoE)

``L_balance`` is ``KL(mean_batch g || uniform)`` (plus the same for the mean posterior code usage
with the categorical prior) against gate / code collapse. ``OT`` is the entropic Kantorovich
cost (paper eq. "OT") between one-step chunks generated from PRIOR samples ``z ~ p_psi(z | s)``
(the inference path, argmax expert with a straight-through gate so gradients reach the gate and
prior) and the expert chunks of a random sub-batch, with ground cost
``mean||a - a'||^2 + ot_state_weight * mean||s - s'||^2`` in normalised units, solved by POT's
log-domain Sinkhorn with a capped iteration count; the loss is ``<plan, cost>`` with the plan
held fixed (its gradient is the gradient of the OT cost, by the envelope theorem).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import ot
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from policies.base import ConfigError, Policy, PolicyConfig
from policies.common.flow import TIME_SCALE
from policies.common.nets import SinusoidalPosEmb, build_backbone, mlp

__all__ = ["VFPConfig", "VariationalFlowPolicy"]

PRIORS = ("categorical", "diffusion")


@dataclasses.dataclass
class VFPConfig(PolicyConfig):
    """VFP settings. The backbone size fields (``mlp_width``, ``mlp_depth``, ``unet_down_dims``)
    size ONE expert; presets make an expert shallower and narrower than FP's network so that the
    K experts together cost about one FP network and one expert less than FP at inference."""

    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {
        "assign_at_zero": False,
        "prediction": "velocity",
        "assign_from_mean": False,
        "assign_draws": 1,
    }

    num_experts: int = 4
    """K flow experts in the MoE decoder."""
    use_moe: bool = True
    """False: one dense decoder (width scaled by sqrt(K), about the K experts' total size)
    conditioned on z through FiLM (z concatenated to the observation condition)."""
    condition_experts_on_z: bool = False
    """Also feed z to the experts. The paper's experts see only (a_t, t, s); z acts via g(z)."""
    prior: str = "categorical"
    """``"categorical"`` (discrete codes, exact KL) or ``"diffusion"`` (continuous z)."""
    num_codes: int = 16
    """Categorical prior: number of discrete codes."""
    code_temperature: float = 1.0
    """Categorical prior: Gumbel-softmax temperature of the straight-through posterior sample."""
    latent_dim: int = 4
    """Diffusion prior: size of z. Categorical: size of the code embedding fed to networks."""
    prior_steps: int = 2
    """Diffusion prior: Euler steps of the latent flow at inference (``prior_nfe``)."""
    posterior_std: float | None = None
    """Diffusion prior: fixed posterior std (pins z's scale); None learns it."""
    kl_weight: float = 1e-2
    """Weight of the KL term (see the module docstring for its exact form per prior)."""
    gate_temperature: float = 1.0
    """Softmax temperature of the gate g(z); lower is sharper (argmax is unaffected)."""
    gate_straight_through: bool = True
    """Train with the hard argmax gate in the forward pass (soft gradients), as at inference.
    Measured on the bimodal toy (500 steps): with the soft gate every expert learned the mode
    average (43% of samples between the modes with OT, 99% without); with this, 0%."""
    assignment: str = "best"
    """How training chunks reach experts. ``"gate"``: through the gate of a posterior code
    sample (straight-through). ``"best"`` (categorical prior, MoE; the default - on Avoiding at
    the quickstart budget it reached 0.49 success / 0.81 entropy vs 0.28 / 0.50 with ``"gate"``,
    measured on the same seeds; the posterior's code carried almost no information about the
    chunk with ``"gate"``): hard-EM responsibilities -
    the expert with the lowest velocity error on the chunk takes it (relaxed winner-take-all,
    ``wta_epsilon`` of the weight spread over the others), the posterior ``q(k | a, s)`` learns to
    predict that expert by cross-entropy, and the prior ``p(k | s)`` learns ``q`` by
    ``KL(q || p)``; codes are then the experts (``num_codes`` is ignored). Applies to the
    categorical prior with MoE; otherwise chunks always go through the gate."""
    prior_temperature: float = 0.5
    """Categorical prior: inference draws from ``softmax(logits / T)``; below 1 it sharpens the
    prior's choice where it is nearly decided (fewer expert switches between replans) and keeps
    even splits even. Training is unaffected. Measured on the current VFP (clean-chunk experts,
    E step from a_0 = 0), Avoiding, 480 held-out episodes from seed 50000, 4 actions per plan:
    T = 0.25 / 0.5 / 1.0 gave success 0.954 / 0.954 / 0.940 and entropy 0.72 / 0.86 / 0.92
    (quickstart-budget checkpoint), paper-protocol seeds 0 / 1 / 2 at 0.25: 0.985 / 0.938 /
    0.954 (entropy 0.72 / 0.69 / 0.76), at 0.5: 0.969 / 0.940 / 0.954 (0.86 / 0.86 / 0.87),
    seed 1 at 1.0: 0.885 (0.92). Earlier (one-step assignment, velocity experts, quickstart
    budget, 100 episodes) T = 1 / 0.5 / 0.25 / 0.1 gave 0.49 / 0.64 / 0.68 / 0.79 success."""
    assign_at_zero: bool = True
    """``assignment="best"``: pick the responsible expert by its error at ``t = 0`` - on the
    one-step inference path, the expert whose one-step chunk ``a_0 + v_k(a_0, 0, s)`` is closest
    to the demo chunk (a k-means step) - instead of at the training sample's random ``t``; one
    extra no-grad pass of the experts. At a random ``t`` the winner of a chunk changed from step
    to step and each expert learned a blend of paths. Measured on Avoiding, 480 demos, 9,000
    steps, seed 0, 100 episodes: success 0.89 (entropy 0.66) vs 0.76 (0.81) at a random ``t``,
    and higher at every checkpoint from 2,000 steps on; 200 demos, 7,000 steps: 0.84 (0.78)."""
    prediction: str = "sample"
    """What an expert's network outputs. ``"velocity"``: ``v_i(a_t, t, s)`` directly (the paper).
    ``"sample"``: the clean chunk ``a1_hat = f_i(a_t, t, s)``, the velocity being
    ``(a1_hat - a_t) / (1 - t)`` - the same flow, reparameterised (as Diffusion Policy's
    ``prediction_type="sample"``), trained on ``||a1_hat - a_1||^2``; the one Euler step from
    ``t = 0`` lands on ``f_i(a_0, 0, s)``, which need not depend on ``a_0``. With velocity
    outputs the one-step chunk ``a_0 + v_i(a_0, 0, s)`` is a committed expert's mean only if the
    network cancels ``a_0`` exactly; measured on Avoiding it did not: one expert's one-step
    chunks from the start state went left or right depending on ``a_0``."""
    assign_from_mean: bool = True
    """``assign_at_zero``: the E step's one-step chunks start from ``a_0 = 0`` (the noise mean)
    instead of noise draws (``assign_draws``), so the responsible expert depends on the chunk and
    the state, not on the noise draw (with the sample's ``a_0`` an expert can take one mode for
    some noise draws and another for others: the noise, not the latent, picks the mode)."""
    assign_draws: int = 1
    """``assign_from_mean=False``: noise draws per chunk in the E step; the responsible expert is
    the one with the lowest one-step error averaged over them (the sample's own ``a_0`` first,
    then fresh draws) - the expected error of the chunk inference would produce, without the
    input ``a_0 = 0`` that the experts never see in training. Measured, not adopted (Avoiding,
    480 demos, 9,000 steps; 480 episodes on held-out seeds from 50000 / the protocol's from
    10000), 4 draws against the default: training seed 1 0.881 / 0.881 vs 0.835 / 0.850
    (entropy 0.83 vs 0.72), seed 0 0.904 / 0.879 vs 0.923 / 0.915; quickstart budget (200
    demos, 7,000 steps) 0.858 / 0.84 (100 episodes; entropy 0.68) vs 0.902 / 0.88 (0.76) - and
    the extra no-grad pass over 4x the batch made a training step ~1.9x FlowPolicy's (vs ~1.0)."""
    zero_time_fraction: float = 0.0
    """``assignment="best"``: share of training samples drawn at ``t = 0`` (the one time that
    one-step inference uses) instead of ``t ~ U(0, 1)``. Measured once (Avoiding, 480 demos,
    9,000 steps, seed 0, first 100 shared episodes): 0.25 gave success 0.90 / 0.98 / 0.92 at
    3k / 6k / 9k steps, entropy 0.74 at 9k, against 0.95 / 0.87 / 0.94 and 0.80 with 0; the
    one-step chunks were closer to the demos (``vfp diagnose``: prior-decode error 0.037 vs
    0.051, noise spread 0.010 vs 0.014) but success no better, so the default stays 0."""
    noise_scale: float = 1.0
    """Inference only: the one-step start noise is ``a_0 ~ N(0, noise_scale^2 I)`` - a sampling
    temperature, as in Glow (training draws ``a_0 ~ N(0, I)`` and is unaffected). Measured, not
    adopted: on the three paper-protocol checkpoints (Avoiding, 480 held-out episodes from seed
    50000) 0.5 / 0.7 / 0.85 / 1.0 gave success 0.901 / 0.915 / 0.904 / 0.892 - all of the gain
    from seed 1 (0.835 -> 0.908 at 0.7; seeds 0 and 2 moved by -0.010 / +0.004) - but on the
    quickstart-budget checkpoint 0.865 / 0.883 / 0.902 at 0.7 / 0.85 / 1.0: no value helps
    both, so the default stays the standard normal. 0 (no noise) was worse: 0.836 vs 0.891."""
    wta_epsilon: float = 0.05
    """``assignment="best"``: share of the flow loss spread evenly over the non-winning experts
    (keeps every expert trained, against dead experts)."""
    balance_weight: float = 0.1
    """Weight of the load-balancing term KL(mean gate usage || uniform)."""
    use_ot: bool = True
    """Add the Kantorovich-OT regulariser."""
    ot_weight: float = 0.1
    """alpha: weight of the OT term."""
    ot_state_weight: float = 1.0
    """lambda: weight of the state distance in the OT ground cost."""
    ot_reg: float = 0.05
    """Entropic regularisation of Sinkhorn (cost units: mean squared normalised distance)."""
    ot_subsample: int = 64
    """OT is computed on this many samples of the batch (keeps it cheap)."""
    ot_iters: int = 50
    """Sinkhorn iteration cap (DESIGN: unconverged defaults cost seconds per step)."""
    encoder_width: int = 128
    """Hidden width of the posterior encoder (training only)."""
    prior_width: int = 128
    """Hidden width of the prior network."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.prior not in PRIORS:
            raise ConfigError(f"prior={self.prior!r}; expected one of {PRIORS}")
        if self.prediction not in ("velocity", "sample"):
            raise ConfigError(f"prediction={self.prediction!r}; expected 'velocity' or 'sample'")
        if self.assignment not in ("gate", "best"):
            raise ConfigError(f"assignment={self.assignment!r}; expected 'gate' or 'best'")
        if self.assignment == "best" and self.use_moe and self.condition_experts_on_z:
            raise ConfigError(
                "assignment='best' needs condition_experts_on_z=False (each code is one expert)"
            )
        for name in ("num_experts", "num_codes", "latent_dim", "prior_steps", "ot_subsample"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("ot_iters", "encoder_width", "prior_width", "assign_draws"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.posterior_std is not None and self.posterior_std <= 0:
            raise ConfigError(f"posterior_std must be > 0 or None, got {self.posterior_std}")
        if self.noise_scale < 0:
            raise ConfigError(f"noise_scale must be >= 0, got {self.noise_scale}")
        for name in ("gate_temperature", "code_temperature", "ot_reg", "prior_temperature"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")


def _dense_config(config: VFPConfig) -> VFPConfig:
    """Sizes of the single decoder used with ``use_moe=False``: about K experts' parameters."""
    k = math.sqrt(config.num_experts)
    g = config.unet_n_groups
    return dataclasses.replace(
        config,
        mlp_width=max(1, round(config.mlp_width * k)),
        unet_down_dims=tuple(max(g, round(d * k / g) * g) for d in config.unet_down_dims),
    )


class LatentFlowPrior(nn.Module):
    """``p_psi(z | s)``: rectified flow over z with an MLP velocity, sampled in few Euler steps.

    The first layer is split into z, s and t parts so that sampling computes the observation
    features once and the step-time features for all steps in one call; each step then costs
    three small matmuls. (A diffusers scheduler object per step made VFP 5x FM's latency.)
    """

    def __init__(self, latent_dim: int, cond_dim: int, width: int, steps: int) -> None:
        super().__init__()
        self.latent_dim, self.steps = latent_dim, steps
        self.time_emb = SinusoidalPosEmb(16)
        self.inp_z = nn.Linear(latent_dim, width)
        self.inp_s = nn.Linear(cond_dim, width, bias=False)
        self.inp_t = nn.Linear(16, width, bias=False)
        self.body = nn.Sequential(
            nn.Mish(), nn.Linear(width, width), nn.Mish(), nn.Linear(width, latent_dim)
        )

    def loss(self, z1: Tensor, s: Tensor) -> Tensor:
        """Flow-matching loss towards (stop-gradient) posterior samples ``z1``."""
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


class VariationalFlowPolicy(Policy):
    """VFP: latent-gated mixture of flow experts with one-step inference (``nfe == 1``).

    See the module docstring for the loss. Diagnostics for ``vfp diagnose`` and the evaluator:
    :meth:`encode` (posterior), :meth:`sample_latent` (prior), :meth:`gate`, :meth:`decode`, and
    ``predict_action_chunk(obs, return_info=True)`` whose info holds the chosen ``"expert"``
    and ``"latent"`` per sample. With the categorical prior a latent is a code index ``[B]``
    (long); with the diffusion prior a vector ``[B, latent_dim]``.
    """

    name = "vfp"
    config_class = VFPConfig

    def __init__(self, config: VFPConfig, stats: Mapping[str, Any] | None = None) -> None:
        super().__init__(config, stats)
        cfg = config
        self.categorical = cfg.prior == "categorical"
        self.num_experts = cfg.num_experts if cfg.use_moe else 1
        # "best" needs one code per expert: with the diffusion prior or a single dense decoder
        # there are none, and chunks reach the decoder through the gate as with "gate".
        self.best_assignment = (
            cfg.assignment == "best" and self.categorical and self.num_experts > 1
        )
        self.num_codes = cfg.num_experts if self.best_assignment else cfg.num_codes
        # Networks that see z (dense decoder, or experts when asked) get it through the condition.
        self.z_in_cond = (not cfg.use_moe) or cfg.condition_experts_on_z
        decoder_cond = self.cond_dim + (cfg.latent_dim if self.z_in_cond else 0)
        decoder_cfg = cfg if cfg.use_moe else _dense_config(cfg)
        self.decoder = build_backbone(decoder_cfg, decoder_cond, num_experts=self.num_experts)

        chunk = cfg.horizon * cfg.action_dim
        q_out = self.num_codes if self.categorical else 2 * cfg.latent_dim
        self.encoder = mlp(chunk + self.cond_dim, cfg.encoder_width, q_out)  # q_phi(z | a, s)
        if self.categorical:
            self.prior_net = mlp(self.cond_dim, cfg.prior_width, self.num_codes)  # p_psi(k | s)
            # Code k's gate logits are column k: the gate of a one-hot code is one lookup.
            self.code_gate = nn.Linear(self.num_codes, self.num_experts, bias=False)
            self.code_embed = (
                nn.Linear(self.num_codes, cfg.latent_dim, bias=False) if self.z_in_cond else None
            )
        else:
            self.prior_net = LatentFlowPrior(
                cfg.latent_dim, self.cond_dim, cfg.prior_width, cfg.prior_steps
            )
            self.gate_net = mlp(cfg.latent_dim, 64, self.num_experts, depth=1)

    # ---- counts ---------------------------------------------------------------------------

    @property
    def nfe(self) -> int:
        """One decoder evaluation (one expert, one Euler step); the prior is ``prior_nfe``."""
        return 1

    @property
    def prior_nfe(self) -> int:
        return 1 if self.categorical else self.config.prior_steps

    def active_parameters(self) -> int:
        """Prior + gate + the decoder's shared encoders and ONE expert (no posterior encoder)."""
        parts: list[nn.Module] = [self.prior_net]
        parts.append(self.code_gate if self.categorical else self.gate_net)
        if self.categorical and self.code_embed is not None:
            parts.append(self.code_embed)
        shared = sum(p.numel() for m in parts for p in m.parameters())
        return shared + self.decoder.active_parameters()

    # ---- latent pieces --------------------------------------------------------------------

    def _one_hot(self, z: Tensor) -> Tensor:
        if z.dtype in (torch.int32, torch.int64):
            return F.one_hot(z, self.num_codes).float()
        return z

    def _gate_logits(self, z: Tensor) -> Tensor:
        if self.best_assignment:  # code k is expert k
            return self._one_hot(z) * 30.0
        if self.categorical:
            if z.dtype in (torch.int32, torch.int64):
                return self.code_gate.weight.t()[z]
            return self.code_gate(z)
        return self.gate_net(z)

    def _decoder_cond(self, s: Tensor, z: Tensor) -> Tensor:
        if not self.z_in_cond:
            return s
        z_feat = self.code_embed(self._one_hot(z)) if self.categorical else z
        return torch.cat([s, z_feat], dim=-1)

    def _prior_sample(
        self, s: Tensor, generator: torch.Generator | None = None, differentiable: bool = False
    ) -> Tensor:
        """z ~ p_psi(z | s): a code index (or a straight-through one-hot when differentiable)."""
        if not self.categorical:
            return self.prior_net.sample(s, generator)
        logits = self.prior_net(s)
        if differentiable:
            return F.gumbel_softmax(logits, tau=self.config.code_temperature, hard=True)
        # Gumbel-max: an exact categorical draw in three elementwise ops (cheaper than
        # multinomial at batch 1, where VFP's latency is overhead-bound).
        u = torch.rand(logits.shape, generator=generator, device=logits.device)
        logits = logits / self.config.prior_temperature
        return (logits - (-u.clamp_min(1e-20).log()).log()).argmax(-1)

    def _velocity_at_zero(self, a0: Tensor, s: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """``v_{i*}(a_0, 0, s)`` of the argmax-gate expert, and ``i*``."""
        t0 = torch.zeros(len(a0), device=a0.device)
        cond = self._decoder_cond(s, z)
        if self.num_experts == 1:
            out = self.decoder(a0, t0, cond)
            expert = torch.zeros(len(a0), dtype=torch.long, device=a0.device)
        else:
            # With one code per expert the code IS the argmax expert: no gate lookup needed.
            expert = z if self.best_assignment else self._gate_logits(z).argmax(-1)
            out = self.decoder.forward_routed(a0, t0, cond, expert)
        return self._to_velocity(out, a0, t0), expert

    def _to_velocity(self, out: Tensor, a_t: Tensor, t: Tensor) -> Tensor:
        """The decoder's output as a velocity (``prediction="sample"``: from the clean chunk)."""
        if self.config.prediction == "velocity":
            return out
        return (out - a_t) / (1 - t).clamp_min(1e-3).view(-1, *([1] * (a_t.dim() - 1)))

    def _flow_error(self, out: Tensor, a0: Tensor, a1: Tensor) -> Tensor:
        """Per-sample flow-matching error ``[..., B]`` of decoder outputs ``out [..., B, H, A]``:
        on the velocity ``a_1 - a_0``, or (``prediction="sample"``) on the clean chunk."""
        target = a1 - a0 if self.config.prediction == "velocity" else a1
        return (out - target).square().flatten(-2).mean(-1)

    # ---- training -------------------------------------------------------------------------

    def _loss(self, s: Tensor, a1: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        if self.best_assignment:
            return self._loss_best_expert(s, a1)
        cfg = self.config
        zero = a1.new_zeros(())
        q_in = torch.cat([a1.flatten(1), s], dim=-1)

        # Posterior sample z ~ q_phi(z | a, s) and the KL / prior terms.
        if self.categorical:
            logits_q = self.encoder(q_in)
            z = F.gumbel_softmax(logits_q, tau=cfg.code_temperature, hard=True)
            log_q = logits_q.log_softmax(-1)
            log_p = self.prior_net(s).log_softmax(-1)
            q = log_q.exp()
            kl = (q * (log_q - log_p)).sum(-1).mean()  # exact KL(q(k|a,s) || p(k|s))
            loss_prior = zero
            code_balance = _kl_to_uniform(q.mean(0))
        else:
            mu, logvar = self.encoder(q_in).chunk(2, dim=-1)
            if cfg.posterior_std is not None:
                logvar = torch.full_like(mu, 2 * math.log(cfg.posterior_std))
            z = mu + (0.5 * logvar).exp() * torch.randn_like(mu)
            kl = 0.5 * (mu.square() + logvar.exp() - 1 - logvar).sum(-1).mean()  # KL(q||N(0,I))
            loss_prior = self.prior_net.loss(z.detach(), s)  # trains p_psi only
            code_balance = zero

        # Flow matching along a_t = (1 - t) a_0 + t a_1, gated by g(z).
        a0 = torch.randn_like(a1)
        t = torch.rand(len(a1), device=a1.device)
        a_t = a0 + t[:, None, None] * (a1 - a0)
        cond = self._decoder_cond(s, z)
        if self.num_experts > 1:
            g = (self._gate_logits(z) / cfg.gate_temperature).softmax(-1)  # [B, K]
            g_used = _straight_through(g) if cfg.gate_straight_through else g
            v = self.decoder(a_t, t * TIME_SCALE, cond)  # all experts: [K, B, H, A]
            err = self._flow_error(v, a0, a1)  # [K, B]
            loss_fm = (g_used.t() * err).sum(0).mean()  # L_MoE
            balance = _kl_to_uniform(g.mean(0)) + code_balance
            gate_max = g.max(-1).values.mean()
        else:
            loss_fm = self._flow_error(self.decoder(a_t, t * TIME_SCALE, cond), a0, a1).mean()
            balance, gate_max = code_balance, a1.new_ones(())

        loss_ot = self._ot_loss(s, a1) if cfg.use_ot and cfg.ot_weight > 0 else zero
        loss = (
            loss_fm
            + cfg.kl_weight * kl
            + loss_prior
            + cfg.balance_weight * balance
            + cfg.ot_weight * loss_ot
        )
        info = {
            "fm": loss_fm,
            "kl": kl,
            "prior": loss_prior,
            "balance": balance,
            "ot": loss_ot,
            "gate_max": gate_max,
        }
        return loss, info

    def _loss_best_expert(self, s: Tensor, a1: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Hard-EM training (``assignment="best"``): responsibilities from the experts' errors."""
        cfg = self.config
        k = self.num_experts
        a0 = torch.randn_like(a1)
        t = torch.rand(len(a1), device=a1.device)
        if cfg.zero_time_fraction > 0:  # the inference time t = 0, trained more often
            t = torch.where(torch.rand_like(t) < cfg.zero_time_fraction, 0.0, t)
        a_t = a0 + t[:, None, None] * (a1 - a0)
        v = self.decoder(a_t, t * TIME_SCALE, s)  # all experts: [K, B, H, A]
        err = self._flow_error(v, a0, a1)  # [K, B]
        if cfg.assign_at_zero:
            with torch.no_grad():  # E step on the inference path: one-step chunks from a0
                m = 1 if cfg.assign_from_mean else cfg.assign_draws
                if cfg.assign_from_mean:
                    e0 = torch.zeros_like(a0)
                elif m == 1:
                    e0 = a0
                else:  # the sample's own a0, then fresh draws: the expected one-step error
                    e0 = torch.cat([a0] + [torch.randn_like(a0) for _ in range(m - 1)])
                s_e, a_e = (s, a1) if m == 1 else (s.repeat(m, 1), a1.repeat(m, 1, 1))
                out = self.decoder(e0, e0.new_zeros(len(e0)), s_e)
                best = self._flow_error(out, e0, a_e).view(k, m, -1).mean(1).argmin(0)
        else:
            best = err.detach().argmin(0)  # E step: the responsible expert per chunk
        weight = F.one_hot(best, k).to(err.dtype) * (1 - cfg.wta_epsilon) + cfg.wta_epsilon / k
        loss_fm = (weight.t() * err).sum(0).mean()  # M step for the experts
        logits_q = self.encoder(torch.cat([a1.flatten(1), s], dim=-1))
        loss_q = F.cross_entropy(logits_q, best)  # amortised E step: q(k | a, s)
        log_q = logits_q.log_softmax(-1).detach()
        log_p = self.prior_net(s).log_softmax(-1)
        kl = (log_q.exp() * (log_q - log_p)).sum(-1).mean()  # trains p(k | s) towards q
        zero = a1.new_zeros(())
        loss_ot = self._ot_loss(s, a1) if cfg.use_ot and cfg.ot_weight > 0 else zero
        usage = F.one_hot(best, k).to(err.dtype).mean(0)
        loss = loss_fm + loss_q + kl + cfg.ot_weight * loss_ot
        info = {
            "fm": loss_fm,
            "kl": kl,
            "posterior_ce": loss_q,
            "balance": _kl_to_uniform(usage),
            "ot": loss_ot,
            "posterior_acc": (best == logits_q.argmax(-1)).float().mean(),
        }
        return loss, info

    def _ot_loss(self, s: Tensor, a1: Tensor) -> Tensor:
        """Entropic K-OT between prior-sampled one-step chunks and expert chunks (sub-batch)."""
        cfg = self.config
        n = min(cfg.ot_subsample, len(a1))
        idx = torch.randperm(len(a1), device=a1.device)[:n]
        s_n, a_n = s[idx], a1[idx]
        z = self._prior_sample(s_n, differentiable=True)
        a0 = torch.randn_like(a_n)
        t0 = torch.zeros(n, device=a1.device)
        v = self._to_velocity(self.decoder(a0, t0, self._decoder_cond(s_n, z)), a0, t0)
        if self.best_assignment:  # z is a straight-through one-hot over the experts
            v = torch.einsum("bk,kbha->bha", z, v)
        elif self.num_experts > 1:  # the argmax expert forward, gate/prior gradients backward
            g = _straight_through((self._gate_logits(z) / cfg.gate_temperature).softmax(-1))
            v = torch.einsum("bk,kbha->bha", g, v)
        a_gen = (a0 + v).flatten(1)
        a_ref = a_n.flatten(1)
        cost = (a_gen[:, None] - a_ref[None]).square().mean(-1)
        cost = cost + cfg.ot_state_weight * (s_n[:, None] - s_n[None]).square().mean(-1)
        # float64: in float32 the log-domain iterations' exp() of strongly negative scores lands
        # on subnormal numbers, which made CPU steps up to 40x slower (measured); 64x64 is cheap.
        cost = cost.double()
        w = torch.full((n,), 1.0 / n, device=a1.device, dtype=cost.dtype)
        # The plan is solved without autograd and the loss is <plan, cost>: by the envelope
        # theorem its gradient w.r.t. the cost is the (converged) plan itself, so backpropagating
        # through the Sinkhorn iterations is unnecessary (it doubled VFP's step time).
        with torch.no_grad():
            plan = ot.sinkhorn(
                w, w, cost.detach(), cfg.ot_reg, method="sinkhorn_log",
                numItermax=cfg.ot_iters, warn=False,
            )  # fmt: skip
        return (plan * cost).sum().to(a1.dtype)

    # ---- inference ------------------------------------------------------------------------

    def start_noise(self, batch: int, generator: torch.Generator | None = None) -> Tensor:
        """The one-step start ``a_0 ~ N(0, noise_scale^2 I)`` inference decodes from."""
        return self.noise(batch, generator) * self.config.noise_scale

    def _sample(
        self, s: Tensor, generator: torch.Generator | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        z = self._prior_sample(s, generator)
        a0 = self.start_noise(len(s), generator)
        v, expert = self._velocity_at_zero(a0, s, z)
        return a0 + v, {"expert": expert, "latent": z}  # one Euler step, dt = 1

    # ---- diagnostics ----------------------------------------------------------------------

    @torch.inference_mode()
    def encode(self, obs: Tensor | np.ndarray, action: Tensor | np.ndarray) -> Tensor:
        """Posterior latent for demonstrated chunks: the most likely code, or the mean of q."""
        s = self.normalized_obs(obs)
        cfg = self.config
        a = torch.as_tensor(action, dtype=torch.float32, device=self.device)
        if a.dim() != 3 or tuple(a.shape[1:]) != (cfg.horizon, cfg.action_dim) or len(a) != len(s):
            raise ValueError(
                f"action has shape {tuple(a.shape)}; expected [B={len(s)}, horizon="
                f"{cfg.horizon}, action_dim={cfg.action_dim}]"
            )
        out = self.encoder(torch.cat([self.normalizer.normalize_action(a).flatten(1), s], -1))
        return out.argmax(-1) if self.categorical else out.chunk(2, dim=-1)[0]

    @torch.inference_mode()
    def sample_latent(
        self, obs: Tensor | np.ndarray, generator: torch.Generator | None = None
    ) -> Tensor:
        """A draw from the prior ``p_psi(z | s)``."""
        return self._prior_sample(self.normalized_obs(obs), generator)

    @torch.inference_mode()
    def gate(self, z: Tensor) -> Tensor:
        """Gate probabilities ``g(z)`` ``[B, K]`` (``[B, 1]`` of ones without MoE)."""
        z = torch.as_tensor(z, device=self.device)
        if self.num_experts == 1:
            return torch.ones(len(z), 1, device=self.device)
        if not self.categorical:
            z = z.float()
        return (self._gate_logits(z) / self.config.gate_temperature).softmax(-1)

    @torch.inference_mode()
    def decode(
        self,
        obs: Tensor | np.ndarray,
        z: Tensor,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """One-step chunk for a given latent, full ``[B, horizon, action_dim]`` in env units;
        ``noise`` is the start ``a_0`` as given (default: ``start_noise``)."""
        s = self.normalized_obs(obs)
        z = torch.as_tensor(z, device=self.device)
        a0 = self.start_noise(len(s), generator) if noise is None else noise.to(self.device)
        v, _ = self._velocity_at_zero(a0, s, z if self.categorical else z.float())
        return self.normalizer.unnormalize_action(a0 + v)

    @torch.inference_mode()
    def posterior(self, obs: Tensor | np.ndarray, action: Tensor | np.ndarray) -> dict[str, Tensor]:
        """Parameters of ``q_phi(z | a, s)`` for diagnostics: ``{"probs", "kl"}`` (categorical;
        ``kl`` = KL(q || p_psi(k | s)) per sample) or ``{"mu", "logvar"}`` (continuous)."""
        s = self.normalized_obs(obs)
        a = torch.as_tensor(action, dtype=torch.float32, device=self.device)
        out = self.encoder(torch.cat([self.normalizer.normalize_action(a).flatten(1), s], -1))
        if self.categorical:
            log_q = out.log_softmax(-1)
            log_p = self.prior_net(s).log_softmax(-1)
            return {"probs": log_q.exp(), "kl": (log_q.exp() * (log_q - log_p)).sum(-1)}
        mu, logvar = out.chunk(2, dim=-1)
        if self.config.posterior_std is not None:
            logvar = torch.full_like(mu, 2 * math.log(self.config.posterior_std))
        return {"mu": mu, "logvar": logvar}


def _kl_to_uniform(p: Tensor) -> Tensor:
    """``KL(p || uniform)`` of a probability vector (0 when every entry is used equally)."""
    p = p.clamp_min(1e-8)
    return (p * (p * p.numel()).log()).sum()


def _straight_through(g: Tensor) -> Tensor:
    """One-hot of ``argmax g`` in the forward pass, gradients of ``g`` in the backward pass."""
    hard = F.one_hot(g.argmax(-1), g.shape[-1]).to(g.dtype)
    return hard - g.detach() + g
