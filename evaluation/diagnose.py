"""``vfp diagnose``: why a VFP works or not, measured on its own training data.

Reports (a VFP whose posterior decodes well can still fail through its prior samples):
- chunk error of one-step chunks decoded from *posterior* latents vs from *prior* samples, each
  against the nearest demonstrated chunk among windows with nearby states (multi-modal data has
  several right answers per state, so "nearest demo chunk" is the fair reference);
- the noise sensitivity of one-step decoding: the spread of chunks decoded for the same state
  and posterior latent from ``NOISE_DRAWS`` noise draws (a committed expert's chunk does not
  depend on ``a_0``; where it does, the noise, not the latent, picks the behaviour);
- latent statistics (code usage and perplexity, or per-dimension spread and KL to N(0, I));
- gate argmax histogram and soft usage, from posterior and from prior latents;
- alignment with ground-truth modes: normalised mutual information between the argmax expert
  (or code) and the demo mode, and the windows of each mode per expert, overall and per
  decision point (for tasks that define one).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.metrics import mutual_information, normalised_mutual_information

#: Noise draws per window for ``decode_noise_spread_posterior``.
NOISE_DRAWS = 8


def _nearest_chunk_error(
    pred: np.ndarray, query_states: np.ndarray, states: np.ndarray, chunks: np.ndarray, k: int
) -> np.ndarray:
    """RMS distance of each predicted chunk to the closest of the ``k`` demo chunks whose
    states are nearest to the query state (all in normalised units)."""
    out = np.empty(len(pred))
    for lo in range(0, len(pred), 256):
        q = query_states[lo : lo + 256]
        d = ((q[:, None, :] - states[None, :, :]) ** 2).sum(-1)
        nn = np.argpartition(d, min(k, d.shape[1] - 1), axis=1)[:, :k]
        cand = chunks[nn]  # [b, k, H*A]
        err = np.sqrt(((cand - pred[lo : lo + 256, None, :]) ** 2).mean(-1)).min(1)
        out[lo : lo + 256] = err
    return out


def _summary(x: np.ndarray) -> dict[str, float]:
    return {
        "mean": float(np.mean(x)),
        "median": float(np.median(x)),
        "p90": float(np.percentile(x, 90)),
    }


def diagnose(
    policy: Any,
    dataset: Any,
    n_windows: int = 1024,
    seed: int = 0,
    neighbours: int = 32,
    env_id: str | None = None,
) -> dict[str, Any]:
    """Diagnostics of a (VFP) policy on a dataset; ``policy`` may be a checkpoint directory and
    ``dataset`` a Minari id or a :class:`demos.SequenceDataset`. Non-VFP policies get the chunk
    error of their own samples only, as a reference."""
    import torch

    import demos
    import policies

    if isinstance(policy, str | Path):
        policy = policies.load_policy(policy)
    policy.eval()
    cfg = policy.config
    if isinstance(dataset, str):
        dataset_id = dataset
        dataset = demos.SequenceDataset(dataset, cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps)
    else:
        dataset_id = getattr(dataset, "dataset_id", None)
    if (dataset.obs_dim, dataset.action_dim) != (cfg.obs_dim, cfg.action_dim):
        raise ValueError(
            f"dataset dims (obs {dataset.obs_dim}, action {dataset.action_dim}) do not fit the "
            f"policy (obs {cfg.obs_dim}, action {cfg.action_dim})"
        )
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(dataset), size=min(n_windows, len(dataset)), replace=False)
    batch = dataset.get_batch(idx)
    obs, act = batch["obs"], batch["action"]
    norm = policy.normalizer
    lo, hi = cfg.n_obs_steps - 1, cfg.n_obs_steps - 1 + cfg.n_action_steps

    # Reference set: every window's current observation and executed chunk, normalised.
    all_idx = np.arange(len(dataset))
    if len(all_idx) > 20000:
        all_idx = rng.choice(all_idx, 20000, replace=False)
    ref = dataset.get_batch(all_idx)

    def n_obs(x):
        return norm.normalize_obs(torch.as_tensor(x[:, -1])).numpy()

    def n_act(x):
        return norm.normalize_action(torch.as_tensor(np.ascontiguousarray(x))).flatten(1).numpy()

    ref_states, ref_chunks = n_obs(ref["obs"]), n_act(ref["action"][:, lo:hi])
    q_states = n_obs(obs)
    gen = torch.Generator().manual_seed(seed)
    report: dict[str, Any] = {
        "policy": policy.name,
        "dataset_id": dataset_id,
        "n_windows": len(idx),
        "neighbours": neighbours,
    }
    with torch.inference_mode():
        sampled = policy.predict_action_chunk(torch.as_tensor(obs), generator=gen).numpy()
    report["chunk_error_policy_samples"] = _summary(
        _nearest_chunk_error(n_act(sampled), q_states, ref_states, ref_chunks, neighbours)
    )
    if not hasattr(policy, "encode"):
        return report

    noise = policy.noise(len(idx), gen)  # a_0 ~ N(0, I), as at inference
    z_post = policy.encode(obs, act)
    z_prior = policy.sample_latent(obs, gen)
    dec_post = policy.decode(obs, z_post, noise=noise).numpy()
    dec_prior = policy.decode(obs, z_prior, noise=noise).numpy()
    own = np.sqrt(((n_act(dec_post) - n_act(act)) ** 2).mean(-1))
    report["chunk_error_posterior_vs_own_chunk"] = _summary(own)
    own_prior = np.sqrt(((n_act(dec_prior) - n_act(act)) ** 2).mean(-1))
    report["chunk_error_prior_vs_own_chunk"] = _summary(own_prior)
    for name, dec in (("posterior", dec_post), ("prior", dec_prior)):
        err = _nearest_chunk_error(
            n_act(dec[:, lo:hi]), q_states, ref_states, ref_chunks, neighbours
        )
        report[f"chunk_error_{name}_decode"] = _summary(err)

    # Noise sensitivity: the same state and latent decoded from several noise draws. A
    # committed expert gives one chunk whatever a_0 is; a large spread means the noise, not
    # the latent, decides (part of) the behaviour - one-step averaging inside an expert.
    draws = np.stack(
        [n_act(policy.decode(obs, z_post, generator=gen).numpy()) for _ in range(NOISE_DRAWS)]
    )
    spread = np.sqrt(((draws - draws.mean(0)) ** 2).mean(-1)).mean(0)
    report["decode_noise_spread_posterior"] = _summary(spread)

    # Latent statistics.
    post = policy.posterior(obs, act)
    if "probs" in post:  # categorical
        probs = post["probs"].numpy()
        codes_post = z_post.numpy()
        codes_prior = z_prior.numpy()
        k = probs.shape[1]
        usage = np.bincount(codes_post, minlength=k) / len(codes_post)
        nz = usage[usage > 0]
        report["latent"] = {
            "kind": "categorical",
            "num_codes": k,
            "posterior_code_usage": usage.round(4).tolist(),
            "posterior_code_perplexity": float(np.exp(-(nz * np.log(nz)).sum())),
            "posterior_max_prob_mean": float(probs.max(1).mean()),
            "prior_code_usage": (np.bincount(codes_prior, minlength=k) / len(codes_prior))
            .round(4)
            .tolist(),
            "kl_posterior_prior_mean": float(post["kl"].mean()),
        }
        latent_labels = codes_post
    else:
        mu, logvar = post["mu"].numpy(), post["logvar"].numpy()
        kl_dim = 0.5 * (mu**2 + np.exp(logvar) - 1 - logvar)
        report["latent"] = {
            "kind": "continuous",
            "posterior_mean_spread_per_dim": mu.std(0).round(4).tolist(),
            "posterior_std_mean_per_dim": np.exp(0.5 * logvar).mean(0).round(4).tolist(),
            "kl_to_standard_normal_per_dim": kl_dim.mean(0).round(4).tolist(),
            "prior_sample_spread_per_dim": z_prior.numpy().std(0).round(4).tolist(),
        }
        latent_labels = None

    # Gate usage.
    g_post = policy.gate(z_post).numpy()
    g_prior = policy.gate(z_prior).numpy()
    k = g_post.shape[1]
    e_post, e_prior = g_post.argmax(1), g_prior.argmax(1)
    report["gate"] = {
        "num_experts": k,
        "argmax_hist_posterior": (np.bincount(e_post, minlength=k) / len(e_post)).round(4).tolist(),
        "argmax_hist_prior": (np.bincount(e_prior, minlength=k) / len(e_prior)).round(4).tolist(),
        "soft_usage_posterior": g_post.mean(0).round(4).tolist(),
        "max_weight_mean_posterior": float(g_post.max(1).mean()),
    }

    # Alignment with ground-truth modes.
    modes = dataset.window_mode[idx]
    labelled = modes >= 0
    if labelled.sum() > 1 and len(np.unique(modes[labelled])) > 1:
        align: dict[str, Any] = {
            "nmi_expert_mode": normalised_mutual_information(e_post[labelled], modes[labelled]),
            "mi_expert_mode_bits": mutual_information(e_post[labelled], modes[labelled])
            / math.log(2),
            "experts_per_mode": _experts_per_label(e_post[labelled], modes[labelled], k),
        }
        if latent_labels is not None:
            align["nmi_code_mode"] = normalised_mutual_information(
                latent_labels[labelled], modes[labelled]
            )
        per_point = _decision_alignment(env_id, obs[:, -1], modes, e_post, k)
        if per_point:
            align["per_decision_point"] = per_point
        report["alignment"] = align
    return report


def _decision_alignment(env_id, current_obs, modes, experts, num_experts) -> dict[str, Any] | None:
    """NMI between the argmax expert and the *local* decision (e.g. which gap of the next row)
    at each decision point, for tasks that answer ``decision_point(obs, mode)``."""
    if env_id is None:
        return None
    import gymnasium as gym

    import vfp_envs

    env = gym.make(env_id)
    task = vfp_envs.task_of(env)
    answers = [task.decision_point(o, int(m)) for o, m in zip(current_obs, modes, strict=True)]
    env.close()
    if not answers or any(a is None for a in answers):
        return None
    points = np.array(answers)
    out = {}
    for point in np.unique(points[:, 0]):
        sel = (points[:, 0] == point) & (points[:, 1] >= 0)
        if sel.sum() < 10 or len(np.unique(points[sel, 1])) < 2:
            continue
        out[f"decision_{int(point)}"] = {
            "windows": int(sel.sum()),
            "nmi": normalised_mutual_information(experts[sel], points[sel, 1]),
            "mi_bits": mutual_information(experts[sel], points[sel, 1]) / math.log(2),
            "experts_per_choice": _experts_per_label(experts[sel], points[sel, 1], num_experts),
        }
    return out


def _experts_per_label(experts: np.ndarray, labels: np.ndarray, k: int) -> dict[str, list[int]]:
    """Windows of each label (mode or choice) per argmax expert: ``{label: [count per expert]}``.
    An MoE expert sees the latent only through the gate, so at one state its chunk cannot depend
    on the label: labels that share an expert at a decision are averaged by it."""
    return {
        str(int(label)): np.bincount(experts[labels == label], minlength=k).tolist()
        for label in np.unique(labels)
    }


def format_report(report: dict[str, Any]) -> str:
    return json.dumps(report, indent=2)
