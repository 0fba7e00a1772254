"""Variational Flow-Matching Policy (VFP, paper section 4): latent mode, MoE flow decoder, K-OT.

Pipeline (paper Fig. 1A): a prior ``p_psi(z | s)`` proposes a latent mode ``z``; a gate ``g(z)``
weights ``K`` flow experts ``v_i(a_t, t, s)``; at inference the argmax-gate expert takes ONE
Euler step from ``a_0 ~ N(0, I)``. In training a posterior ``q_phi(z | a, s)`` supplies ``z``.
The prior is a module (:mod:`policies.priors`): ``"categorical"`` (discrete codes, exact KL) or
``"diffusion"`` (the paper's continuous ``z`` with a latent-flow prior).

Each expert outputs the clean chunk (``prediction="sample"``): ``f_i(a_t, t, s)``, whose
velocity is ``(f_i - a_t) / (1 - t)``, so the one Euler step from ``t = 0`` lands on
``f_i(a_0, 0, s)``, and its errors are on the chunk, ``||f_i - a_1||^2`` (the velocity error
weighted by ``(1 - t)^2``); with ``"velocity"`` the network outputs ``v_i`` and the errors are
those of the paper's equations.

Training sends each chunk to the experts by one of two schemes (``assignment``):

* ``"best"`` (categorical prior, ``K > 1``): hard EM with one code per expert. E step: the
  expert whose prediction is closest to the chunk is responsible (``e_step`` says where the
  experts are compared: by default the one-step chunk from the noise mean ``a_0 = 0`` at
  ``t = 0``, the inference path, so the choice does not depend on the noise draw). M step:
  ``L = sum_i w_i ||f_i - a_1||^2 + CE(q_phi(k | a, s), k*) + KL(sg q_phi || p_psi) + alpha OT``
  with ``w`` the relaxed winner-take-all weights (``wta_epsilon``): the experts fit their
  chunks, the posterior learns the responsibilities, the prior learns the posterior. With
  ``e_step_temperature > 0`` the responsibilities start soft, ``softmax(-err / T)``, and harden
  as ``T`` is annealed (deterministic annealing instead of hard EM from the first step). With
  ``e_step_episodes > 0`` the E step assigns whole demonstrations instead of windows, balanced
  over the experts, so that an expert serves a demonstration in all its phases. With
  ``expert_splits > 0`` training makes split-and-merge moves: the expert with the largest
  residual error is copied onto the most redundant one, so that two modes one expert averaged
  can part.
* ``"gate"`` (paper eq. ``L_total``; also whenever ``"best"`` does not apply): a posterior
  sample's gate routes the chunk (straight-through: the argmax expert forward, as at inference)::

    L = L_MoE + kl_weight * KL + L_prior + balance_weight * L_balance + ot_weight * OT
    L_MoE = E sum_i g_i(z) ||v_i(a_t, t, s) - (a_1 - a_0)||^2      (paper eq. L_MoE)

  ``KL`` and ``L_prior`` are the prior module's terms; ``L_balance`` is ``KL(mean_batch g ||
  uniform)`` plus the prior's balance term on the posterior's code usage.

``OT`` is the entropic Kantorovich cost (paper eq. "OT") between one-step chunks generated from
PRIOR samples ``z ~ p_psi(z | s)`` (the inference path, argmax expert with a straight-through
gate so gradients reach the gate and prior) and the expert chunks of a random sub-batch, with
ground cost ``mean||a - a'||^2 + ot_state_weight * mean||s - s'||^2`` in normalised units,
solved by POT's log-domain Sinkhorn with a capped iteration count; the loss is ``<plan, cost>``
with the plan held fixed (its gradient is the gradient of the OT cost, by the envelope theorem).

Checkpoints of config version 1 (before ``e_step`` and the prior modules) load: fields and
weight names are carried over, options that no longer exist and only shaped training are
dropped, and one whose inference used a removed option is refused with the way to retrain.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import ot
import torch
import torch.nn.functional as F
from torch import Tensor

from policies.base import ConfigError, Policy, PolicyConfig
from policies.common.flow import TIME_SCALE
from policies.common.nets import build_backbone, mlp
from policies.priors import CategoricalPrior, DiffusionPrior, LatentPrior, kl_to_uniform

__all__ = ["VFPConfig", "VariationalFlowPolicy"]

PRIORS = ("categorical", "diffusion")
ASSIGNMENTS = ("best", "gate")
E_STEPS = ("mean_at_zero", "draw_at_zero", "random_t")
PREDICTIONS = ("velocity", "sample")

_RETRAIN = "retrain it: vfp train --policy vfp --dataset <id> --out <dir>"
#: ``expert_splits``: rate of the running per-expert statistics, and the relative size of the
#: perturbation a copied expert gets (of each weight tensor's spread).
SPLIT_STATS_RATE = 0.01
SPLIT_NOISE = 0.01


@dataclasses.dataclass
class VFPConfig(PolicyConfig):
    """VFP settings. The backbone size fields (``mlp_width``, ``mlp_depth``, ``unet_down_dims``)
    size ONE expert; presets make an expert shallower and narrower than FP's network so that the
    K experts together cost about one FP network and one expert less than FP at inference."""

    VERSION: ClassVar[int] = 2
    INFERENCE_FIELDS: ClassVar[tuple[str, ...]] = (
        "n_action_steps",
        "prior_temperature",
        "prior_steps",
    )

    num_experts: int = 4
    """K flow experts in the MoE decoder."""
    use_moe: bool = True
    """False: one dense decoder (width x sqrt(K)) that gets z in its condition ("w/o MoE")."""
    prior: str = "categorical"
    """The prior module: ``"categorical"`` (discrete codes) or ``"diffusion"`` (continuous z)."""
    assignment: str = "best"
    """How training chunks reach experts: ``"best"`` (hard EM) or ``"gate"`` (eq. L_MoE)."""
    e_step: str = "mean_at_zero"
    """``"best"``'s E step: experts compared by one-step chunks from a_0 = 0 (``"mean_at_zero"``)
    or the sample's noise draw (``"draw_at_zero"``), or by the error at its t (``"random_t"``)."""
    prediction: str = "sample"
    """Expert output: the clean chunk (``"sample"``) or the velocity (``"velocity"``, eq. L_FM)."""
    wta_epsilon: float = 0.05
    """``"best"``: share of the flow loss spread evenly over the non-responsible experts."""
    e_step_temperature: float = 0.0
    """``"best"``: start temperature of soft responsibilities ``softmax(-err / T)`` (0: hard EM
    throughout). ``T`` falls geometrically, 1000-fold, over the first ``e_step_anneal`` of
    training, then the E step is hard (deterministic annealing: the experts split the chunks at
    a state one cluster at a time, as ``T`` passes each split's critical temperature)."""
    e_step_anneal: float = 0.5
    """``"best"`` with ``e_step_temperature > 0``: fraction of training the annealing lasts."""
    e_step_episodes: int = 0
    """``"best"``: 0 - the E step assigns each window on its own. ``N > 0`` - each of the
    training set's ``N`` demonstrations keeps one expert for all its windows: the experts are
    compared by a running mean of their E-step errors over the demonstration's windows, and an
    exact optimal-transport assignment with equal mass per expert gives each expert about
    ``N / K`` demonstrations (without the balance the expert that fits most demos best takes
    them all). Needs batches with ``"episode"`` indices (``demos.SequenceDataset`` has them)."""
    e_step_episode_rate: float = 0.05
    """``e_step_episodes > 0``: weight of a batch's windows in a demonstration's running error."""
    prior_from_e_step: bool = False
    """``"best"``: train the prior on the E step's experts (cross-entropy) instead of towards
    the posterior (KL), so that it need not inherit an unsure posterior's spread."""
    expert_splits: int = 0
    """``"best"``: split-and-merge moves during training (0: none). A move copies the expert
    with the largest residual E-step error (summed over its windows) onto the expert whose
    windows lose the least by going to their second-best expert, with a small perturbation;
    the hard E step then divides the copied expert's windows between the two copies along
    their largest disagreement - two modes that one expert averaged (split-and-merge EM,
    Ueda et al. 2000). Needs one training process."""
    expert_split_every: float = 0.1
    """``expert_splits > 0``: fraction of training between moves (the first at this fraction)."""
    num_codes: int = 16
    """Categorical prior with ``"gate"``: number of codes (``"best"`` uses one per expert)."""
    code_temperature: float = 1.0
    """Categorical prior: Gumbel-softmax temperature of relaxed code samples in training."""
    prior_temperature: float = 0.5
    """Categorical prior: inference draws codes from ``softmax(logits / prior_temperature)``."""
    latent_dim: int = 4
    """Diffusion prior: size of z; categorical: size of the code embedding a dense decoder sees."""
    prior_steps: int = 2
    """Diffusion prior: Euler steps of the latent flow at inference (``prior_nfe``)."""
    kl_weight: float = 1e-2
    """``"gate"``: weight of the prior's KL term (eq. L_VFP)."""
    balance_weight: float = 0.1
    """``"gate"``: weight of the load-balancing term (gate and code usage vs uniform)."""
    use_ot: bool = True
    """Add the Kantorovich-OT regulariser (eq. OT loss)."""
    ot_weight: float = 0.1
    """alpha: weight of the OT term (eq. OT loss)."""
    ot_state_weight: float = 1.0
    """lambda: weight of the state distance in the OT ground cost."""
    ot_reg: float = 0.05
    """Entropic regularisation of Sinkhorn (cost units: mean squared normalised distance)."""
    ot_subsample: int = 64
    """Batch samples the OT term is computed on."""
    ot_iters: int = 50
    """Sinkhorn iteration cap."""
    encoder_width: int = 128
    """Hidden width of the posterior encoder q_phi (training only)."""
    prior_width: int = 128
    """Hidden width of the prior network p_psi."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_choice("prior", PRIORS)
        self._check_choice("assignment", ASSIGNMENTS)
        self._check_choice("e_step", E_STEPS)
        self._check_choice("prediction", PREDICTIONS)
        for name in (
            "num_experts", "num_codes", "latent_dim", "prior_steps", "ot_subsample", "ot_iters",
            "encoder_width", "prior_width",
        ):  # fmt: skip
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("code_temperature", "ot_reg", "prior_temperature"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.e_step_temperature < 0:
            raise ConfigError(f"e_step_temperature must be >= 0, got {self.e_step_temperature}")
        if not 0 < self.e_step_anneal <= 1:
            raise ConfigError(f"e_step_anneal must be in (0, 1], got {self.e_step_anneal}")
        if self.e_step_episodes < 0:
            raise ConfigError(f"e_step_episodes must be >= 0, got {self.e_step_episodes}")
        if not 0 < self.e_step_episode_rate <= 1:
            raise ConfigError(
                f"e_step_episode_rate must be in (0, 1], got {self.e_step_episode_rate}"
            )
        if self.expert_splits < 0:
            raise ConfigError(f"expert_splits must be >= 0, got {self.expert_splits}")
        if self.expert_splits and not 0 < self.expert_split_every * self.expert_splits < 1:
            raise ConfigError(
                f"expert_splits={self.expert_splits} moves every {self.expert_split_every} of "
                "training do not all fall inside training; expected expert_split_every in "
                f"(0, {1 / self.expert_splits:.3g})"
            )
        if self.expert_splits and self.e_step_episodes:
            raise ConfigError(
                "expert_splits > 0 moves experts under the per-window E step; it does not "
                f"combine with e_step_episodes={self.e_step_episodes} (set one of them to 0)"
            )
        if self.e_step_episodes and self.e_step_temperature > 0:
            raise ConfigError(
                "e_step_episodes > 0 assigns whole demonstrations by hard EM; it does not combine "
                f"with e_step_temperature={self.e_step_temperature} (set one of them to 0)"
            )

    @classmethod
    def upgrade(cls, fields: dict[str, Any], version: int) -> dict[str, Any]:
        """Version 1 -> 2: ``assign_at_zero`` / ``assign_from_mean`` become ``e_step``; the
        removed options are dropped where only training used them, refused where inference did."""
        if version >= 2:
            return fields
        # A version-1 checkpoint written before a field existed had that time's behaviour.
        old = {"assign_at_zero": False, "prediction": "velocity", "assign_from_mean": False}
        old.update(fields)
        acts_on = {
            "noise_scale": old.get("noise_scale", 1.0) != 1.0,
            "condition_experts_on_z": old.get("condition_experts_on_z", False)
            and old.get("use_moe", True),
        }
        for name, used in acts_on.items():
            if used:
                raise ConfigError(
                    f"{name}={old[name]!r} is no longer a VFP option and this checkpoint's "
                    f"actions depend on it; {_RETRAIN}"
                )
        at_zero, from_mean = old.pop("assign_at_zero"), old.pop("assign_from_mean")
        old["e_step"] = (
            "random_t" if not at_zero else "mean_at_zero" if from_mean else "draw_at_zero"
        )
        for name in (
            "assign_draws", "zero_time_fraction", "noise_scale", "condition_experts_on_z",
            "gate_temperature", "gate_straight_through", "posterior_std",
        ):  # fmt: skip
            old.pop(name, None)
        return old


def _dense_config(config: VFPConfig) -> VFPConfig:
    """Sizes of the single decoder used with ``use_moe=False``: about K experts' parameters."""
    k = math.sqrt(config.num_experts)
    g = config.unet_n_groups
    return dataclasses.replace(
        config,
        mlp_width=max(1, round(config.mlp_width * k)),
        unet_down_dims=tuple(max(g, round(d * k / g) * g) for d in config.unet_down_dims),
    )


#: Version-1 weight names -> today's (the prior's networks moved into the prior module).
_STATE_RENAMES_V1 = {
    "prior_net.": "prior.net.",
    "code_gate.": "prior.gate.",
    "gate_net.": "prior.gate.",
    "code_embed.": "prior.embed.",
}


class VariationalFlowPolicy(Policy):
    """VFP: latent-gated mixture of flow experts with one-step inference (``nfe == 1``).

    See the module docstring for the losses. Diagnostics for ``vfp diagnose`` and the evaluator:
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
        categorical = cfg.prior == "categorical"
        self.num_experts = cfg.num_experts if cfg.use_moe else 1
        # "best" needs one code per expert: with the diffusion prior or a single dense decoder
        # there are none, and chunks reach the decoder through the gate as with "gate".
        best = cfg.assignment == "best" and categorical and self.num_experts > 1
        self.assignment = "best" if best else "gate"
        num_codes = cfg.num_experts if best else cfg.num_codes
        # The dense decoder sees z through its condition; experts see it only through g(z).
        self.z_in_cond = not cfg.use_moe
        decoder_cond = self.cond_dim + (cfg.latent_dim if self.z_in_cond else 0)
        decoder_cfg = cfg if cfg.use_moe else _dense_config(cfg)
        self.decoder = build_backbone(decoder_cfg, decoder_cond, num_experts=self.num_experts)

        # Built in this order (decoder, encoder, prior): the order fixes the initialisation.
        chunk = cfg.horizon * cfg.action_dim
        q_dim = num_codes if categorical else 2 * cfg.latent_dim
        self.encoder = mlp(chunk + self.cond_dim, cfg.encoder_width, q_dim)  # q_phi(z | a, s)
        self.prior: LatentPrior
        if categorical:
            self.prior = CategoricalPrior(
                self.cond_dim, num_codes, self.num_experts, cfg.prior_width, cfg.latent_dim,
                embed=self.z_in_cond, code_temperature=cfg.code_temperature,
                prior_temperature=cfg.prior_temperature,
            )  # fmt: skip
        else:
            self.prior = DiffusionPrior(
                self.cond_dim, cfg.latent_dim, self.num_experts, cfg.prior_width, cfg.prior_steps
            )
        assert self.prior.posterior_dim == q_dim
        self.splitting = self.assignment == "best" and cfg.expert_splits > 0
        if self.splitting:  # residual / redundancy per expert (running means) and moves done
            self.register_buffer("split_stats", torch.zeros(2, self.num_experts))
            self.register_buffer("split_moves", torch.zeros((), dtype=torch.long))
        self.episode_scope = self.assignment == "best" and cfg.e_step_episodes > 0
        if self.episode_scope:  # the E step's state: running errors, [demonstration, expert]
            self.register_buffer("episode_error", torch.zeros(cfg.e_step_episodes, cfg.num_experts))
            self.register_buffer("episode_seen", torch.zeros(cfg.e_step_episodes))

    @classmethod
    def upgrade_state(cls, state: dict[str, Tensor], version: int) -> dict[str, Tensor]:
        if version >= 2:
            return state
        renamed = {}
        for key, value in state.items():
            for old, new in _STATE_RENAMES_V1.items():
                if key.startswith(old):
                    key = new + key[len(old) :]
                    break
            renamed[key] = value
        return renamed

    # ---- counts ---------------------------------------------------------------------------

    @property
    def nfe(self) -> int:
        """One decoder evaluation (one expert, one Euler step); the prior is ``prior_nfe``."""
        return 1

    @property
    def prior_nfe(self) -> int:
        return self.prior.nfe

    def active_parameters(self) -> int:
        """Prior + gate + the decoder's shared encoders and ONE expert (no posterior encoder)."""
        shared = sum(p.numel() for p in self.prior.parameters())
        return shared + self.decoder.active_parameters()

    # ---- latent pieces --------------------------------------------------------------------

    def _gate_logits(self, z: Tensor) -> Tensor:
        if self.assignment == "best":  # code k is expert k (the prior's gate goes unused)
            return self.prior.one_hot(z) * 30.0
        return self.prior.gate_logits(z)

    def _decoder_cond(self, s: Tensor, z: Tensor) -> Tensor:
        if not self.z_in_cond:
            return s
        return torch.cat([s, self.prior.features(z)], dim=-1)

    def _velocity_at_zero(self, a0: Tensor, s: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """``v_{i*}(a_0, 0, s)`` of the argmax-gate expert, and ``i*``."""
        t0 = torch.zeros(len(a0), device=a0.device)
        cond = self._decoder_cond(s, z)
        if self.num_experts == 1:
            out = self.decoder(a0, t0, cond)
            expert = torch.zeros(len(a0), dtype=torch.long, device=a0.device)
        else:
            # With one code per expert the code IS the argmax expert: no gate lookup needed.
            expert = z if self.assignment == "best" else self._gate_logits(z).argmax(-1)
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
        if self.assignment == "best":
            return self._loss_best(s, a1)
        return self._loss_gate(s, a1)

    def _batch_loss(
        self, s: Tensor, a1: Tensor, batch: Mapping[str, Tensor]
    ) -> tuple[Tensor, dict[str, Tensor]]:
        if not self.episode_scope:
            return self._loss(s, a1)
        if "episode" not in batch:
            raise ValueError(
                f"e_step_episodes={self.config.e_step_episodes} needs the batch's 'episode' "
                f"indices; the batch has {sorted(batch)}"
            )
        return self._loss_best(s, a1, batch["episode"].to(self.device).long())

    def check_training_data(self, dataset: Any) -> None:
        cfg = self.config
        # The E step's running state (moves chosen, demonstrations' errors) lives in one
        # process; the trainer's processes (torchrun) would each keep their own.
        one_process = [f"expert_splits={cfg.expert_splits}"] if self.splitting else []
        one_process += [f"e_step_episodes={cfg.e_step_episodes}"] if self.episode_scope else []
        if one_process and int(os.environ.get("WORLD_SIZE", "1")) > 1:
            raise ValueError(
                f"{' and '.join(one_process)} (the E step's running state lives in one "
                "process): train it with one process"
            )
        if not self.episode_scope:
            return
        n = cfg.e_step_episodes
        if "episode" not in dataset.get_batch(np.array([0])):
            raise ValueError(
                f"e_step_episodes={n} needs windows with 'episode' indices; this dataset's "
                "get_batch does not give them"
            )
        lengths = getattr(dataset, "episode_lengths", None)
        if lengths is not None and len(lengths) != n:
            raise ValueError(
                f"e_step_episodes={n} but the dataset holds {len(lengths)} demonstrations; "
                f"set e_step_episodes={len(lengths)}"
            )

    @torch.no_grad()
    def _episode_experts(self, episode: Tensor, e_err: Tensor) -> Tensor:
        """The expert of each window's demonstration (``e_step_episodes > 0``): the running
        errors of the batch's demonstrations are updated with the windows' E-step errors
        ``e_err [K, B]``, then every demonstration seen so far gets an expert by exact OT with
        equal mass per expert on those errors."""
        n, k = self.config.e_step_episodes, self.num_experts
        if len(episode) and (int(episode.min()) < 0 or int(episode.max()) >= n):
            bad = episode[(episode < 0) | (episode >= n)][0]
            raise ValueError(
                f"batch episode index {int(bad)} out of range; e_step_episodes={n} expects "
                f"0..{n - 1}"
            )
        counts = e_err.new_zeros(n).index_add_(0, episode, torch.ones_like(e_err[0]))
        sums = e_err.new_zeros(n, k).index_add_(0, episode, e_err.t())
        hit = counts > 0
        mean = sums[hit] / counts[hit, None]
        rate = torch.where(self.episode_seen[hit] > 0, self.config.e_step_episode_rate, 1.0)
        self.episode_error[hit] += rate[:, None] * (mean - self.episode_error[hit])
        self.episode_seen[hit] = 1.0
        seen = torch.nonzero(self.episode_seen > 0).squeeze(1)
        cost = self.episode_error[seen].double().cpu()
        plan = ot.emd(
            torch.full((len(seen),), 1.0 / len(seen), dtype=torch.float64),
            torch.full((k,), 1.0 / k, dtype=torch.float64),
            cost,
        )
        expert = torch.full((n,), -1, dtype=torch.long)
        expert[seen.cpu()] = plan.argmax(1)
        return expert.to(episode.device)[episode]

    def _loss_gate(self, s: Tensor, a1: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """``assignment="gate"``: the gate of a posterior sample routes each chunk."""
        cfg = self.config
        zero = a1.new_zeros(())
        q = self.encoder(torch.cat([a1.flatten(1), s], dim=-1))
        z = self.prior.posterior_sample(q)  # z ~ q_phi(z | a, s)
        kl, code_balance = self.prior.kl(q, s)
        kl = kl.mean()
        loss_prior = self.prior.loss(z.detach(), s)

        # Flow matching along a_t = (1 - t) a_0 + t a_1, gated by g(z).
        a0 = torch.randn_like(a1)
        t = torch.rand(len(a1), device=a1.device)
        a_t = a0 + t[:, None, None] * (a1 - a0)
        cond = self._decoder_cond(s, z)
        if self.num_experts > 1:
            g = self._gate_logits(z).softmax(-1)  # [B, K]
            g_used = _straight_through(g)  # the argmax expert, as at inference
            v = self.decoder(a_t, t * TIME_SCALE, cond)  # all experts: [K, B, H, A]
            err = self._flow_error(v, a0, a1)  # [K, B]
            loss_fm = (g_used.t() * err).sum(0).mean()  # L_MoE
            balance = kl_to_uniform(g.mean(0)) + code_balance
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

    def _loss_best(
        self, s: Tensor, a1: Tensor, episode: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``assignment="best"``: hard EM, responsibilities from the experts' errors (of each
        window, or with ``episode`` of each window's demonstration)."""
        cfg = self.config
        k = self.num_experts
        moves = int(self.split_moves) if self.splitting and self.training else cfg.expert_splits
        splitting = moves < cfg.expert_splits
        if splitting and self.train_progress >= (moves + 1) * cfg.expert_split_every:
            self._split_and_merge()
        a0 = torch.randn_like(a1)
        t = torch.rand(len(a1), device=a1.device)
        a_t = a0 + t[:, None, None] * (a1 - a0)
        v = self.decoder(a_t, t * TIME_SCALE, s)  # all experts: [K, B, H, A]
        err = self._flow_error(v, a0, a1)  # [K, B]
        if cfg.e_step == "random_t":
            e_err = err.detach()
        else:  # on the inference path: each expert's one-step chunk from a_0 at t = 0
            with torch.no_grad():
                e0 = torch.zeros_like(a0) if cfg.e_step == "mean_at_zero" else a0
                out = self.decoder(e0, e0.new_zeros(len(e0)), s)
                e_err = self._flow_error(out, e0, a1)
        best = e_err.argmin(0) if episode is None else self._episode_experts(episode, e_err)
        if splitting:  # until the last move: its statistics choose the moves
            self._track_split_stats(e_err.detach(), best)
        temperature = 0.0
        if cfg.e_step_temperature > 0 and self.train_progress < cfg.e_step_anneal:
            temperature = cfg.e_step_temperature * 1e-3 ** (self.train_progress / cfg.e_step_anneal)
        if temperature > 0:  # deterministic annealing: soft responsibilities that harden
            resp = (-e_err.t() / temperature).softmax(-1)  # [B, K]
        else:
            resp = F.one_hot(best, k).to(err.dtype)
        weight = resp * (1 - cfg.wta_epsilon) + cfg.wta_epsilon / k
        loss_fm = (weight.t() * err).sum(0).mean()  # M step for the experts
        logits_q = self.encoder(torch.cat([a1.flatten(1), s], dim=-1))
        target = resp if temperature > 0 else best  # the E step's responsibilities
        loss_q = F.cross_entropy(logits_q, target)  # q(k | a, s)
        if cfg.prior_from_e_step:  # p(k | s) learns the E step's experts themselves
            kl = F.cross_entropy(self.prior.logits(s), target)
        else:
            kl = self.prior.kl(logits_q.detach(), s)[0].mean()  # trains p(k | s) towards q
        zero = a1.new_zeros(())
        loss_ot = self._ot_loss(s, a1) if cfg.use_ot and cfg.ot_weight > 0 else zero
        usage = F.one_hot(best, k).to(err.dtype).mean(0)
        loss = loss_fm + loss_q + kl + cfg.ot_weight * loss_ot
        info = {
            "fm": loss_fm,
            "kl": kl,
            "posterior_ce": loss_q,
            "balance": kl_to_uniform(usage),
            "ot": loss_ot,
            "posterior_acc": (best == logits_q.argmax(-1)).float().mean(),
        }
        return loss, info

    @torch.no_grad()
    def _track_split_stats(self, e_err: Tensor, best: Tensor) -> None:
        """Running means (rate ``SPLIT_STATS_RATE``) of each expert's residual E-step error and of
        what its windows would lose at their second-best expert, both summed per batch window."""
        two = e_err.topk(2, dim=0, largest=False).values  # [2, B]: best and second-best errors
        batch = torch.stack([two[0], two[1] - two[0]])  # [2, B]
        sums = e_err.new_zeros(2, self.num_experts).index_add_(1, best, batch) / len(best)
        self.split_stats += SPLIT_STATS_RATE * (sums - self.split_stats)

    @torch.no_grad()
    def _split_and_merge(self) -> None:
        """One move (``expert_splits``): expert ``i`` (largest residual) is copied onto expert
        ``j`` (least redundant loss), decoder weights perturbed by ``SPLIT_NOISE`` of their
        spread, the posterior's and the prior's logits of ``j`` set to ``i``'s."""
        residual, loss = self.split_stats.clone()
        i = int(residual.argmax())
        loss[i] = torch.inf  # the copy goes onto another expert
        j = int(loss.argmin())
        self.decoder.copy_expert(i, j, SPLIT_NOISE)
        for head in (self.encoder[-1], self.prior.net[-1]):
            head.weight[j] = head.weight[i]
            head.bias[j] = head.bias[i]
        self.split_stats.zero_()
        self.split_moves += 1

    def _ot_loss(self, s: Tensor, a1: Tensor) -> Tensor:
        """Entropic K-OT between prior-sampled one-step chunks and expert chunks (sub-batch)."""
        cfg = self.config
        n = min(cfg.ot_subsample, len(a1))
        idx = torch.randperm(len(a1), device=a1.device)[:n]
        s_n, a_n = s[idx], a1[idx]
        z = self.prior.sample_relaxed(s_n)
        a0 = torch.randn_like(a_n)
        t0 = torch.zeros(n, device=a1.device)
        v = self._to_velocity(self.decoder(a0, t0, self._decoder_cond(s_n, z)), a0, t0)
        if self.assignment == "best":  # z is a straight-through one-hot over the experts
            v = torch.einsum("bk,kbha->bha", z, v)
        elif self.num_experts > 1:  # the argmax expert forward, gate/prior gradients backward
            g = _straight_through(self._gate_logits(z).softmax(-1))
            v = torch.einsum("bk,kbha->bha", g, v)
        a_gen = (a0 + v).flatten(1)
        a_ref = a_n.flatten(1)
        cost = (a_gen[:, None] - a_ref[None]).square().mean(-1)
        cost = cost + cfg.ot_state_weight * (s_n[:, None] - s_n[None]).square().mean(-1)
        # float64: in float32 the log-domain iterations' exp() of strongly negative scores lands
        # on subnormal numbers, which makes CPU steps far slower; 64x64 is cheap.
        cost = cost.double()
        w = torch.full((n,), 1.0 / n, device=a1.device, dtype=cost.dtype)
        # The plan is solved without autograd and the loss is <plan, cost>: by the envelope
        # theorem its gradient w.r.t. the cost is the (converged) plan itself, so backpropagating
        # through the Sinkhorn iterations is unnecessary.
        with torch.no_grad():
            plan = ot.sinkhorn(
                w, w, cost.detach(), cfg.ot_reg, method="sinkhorn_log",
                numItermax=cfg.ot_iters, warn=False,
            )  # fmt: skip
        return (plan * cost).sum().to(a1.dtype)

    # ---- inference ------------------------------------------------------------------------

    def _sample(
        self, s: Tensor, generator: torch.Generator | None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        z = self.prior.sample(s, generator)
        a0 = self.noise(len(s), generator)
        v, expert = self._velocity_at_zero(a0, s, z)
        return a0 + v, {"expert": expert, "latent": z}  # one Euler step, dt = 1

    # ---- diagnostics ----------------------------------------------------------------------

    def _posterior_out(
        self, obs: Tensor | np.ndarray, action: Tensor | np.ndarray
    ) -> tuple[Tensor, Tensor]:
        """The posterior encoder's output for demonstrated chunks, and the normalised obs."""
        s = self.normalized_obs(obs)
        cfg = self.config
        a = torch.as_tensor(action, dtype=torch.float32, device=self.device)
        if a.dim() != 3 or tuple(a.shape[1:]) != (cfg.horizon, cfg.action_dim) or len(a) != len(s):
            raise ValueError(
                f"action has shape {tuple(a.shape)}; expected [B={len(s)}, horizon="
                f"{cfg.horizon}, action_dim={cfg.action_dim}]"
            )
        q = self.encoder(torch.cat([self.normalizer.normalize_action(a).flatten(1), s], -1))
        return q, s

    @torch.inference_mode()
    def encode(self, obs: Tensor | np.ndarray, action: Tensor | np.ndarray) -> Tensor:
        """Posterior latent for demonstrated chunks: the most likely code, or the mean of q."""
        q, _ = self._posterior_out(obs, action)
        return self.prior.posterior_mode(q)

    @torch.inference_mode()
    def sample_latent(
        self, obs: Tensor | np.ndarray, generator: torch.Generator | None = None
    ) -> Tensor:
        """A draw from the prior ``p_psi(z | s)``."""
        return self.prior.sample(self.normalized_obs(obs), generator)

    @torch.inference_mode()
    def gate(self, z: Tensor) -> Tensor:
        """Gate probabilities ``g(z)`` ``[B, K]`` (``[B, 1]`` of ones without MoE)."""
        z = torch.as_tensor(z, device=self.device)
        if self.num_experts == 1:
            return torch.ones(len(z), 1, device=self.device)
        return self._gate_logits(self.prior.as_latent(z)).softmax(-1)

    @torch.inference_mode()
    def decode(
        self,
        obs: Tensor | np.ndarray,
        z: Tensor,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """One-step chunk for a given latent, full ``[B, horizon, action_dim]`` in env units;
        ``noise`` is the start ``a_0`` as given (default: a standard-normal draw)."""
        s = self.normalized_obs(obs)
        z = self.prior.as_latent(torch.as_tensor(z, device=self.device))
        a0 = self.noise(len(s), generator) if noise is None else noise.to(self.device)
        v, _ = self._velocity_at_zero(a0, s, z)
        return self.normalizer.unnormalize_action(a0 + v)

    @torch.inference_mode()
    def posterior(self, obs: Tensor | np.ndarray, action: Tensor | np.ndarray) -> dict[str, Tensor]:
        """Parameters of ``q_phi(z | a, s)`` for diagnostics: ``{"probs", "kl"}`` (categorical;
        ``kl`` = KL(q || p_psi(k | s)) per sample) or ``{"mu", "logvar"}`` (continuous)."""
        q, s = self._posterior_out(obs, action)
        return self.prior.posterior_params(q, s)


def _straight_through(g: Tensor) -> Tensor:
    """One-hot of ``argmax g`` in the forward pass, gradients of ``g`` in the backward pass."""
    hard = F.one_hot(g.argmax(-1), g.shape[-1]).to(g.dtype)
    return hard - g.detach() + g
