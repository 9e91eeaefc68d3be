"""Losses as pure functions of tensors (no optimiser, logger, agent or global RNG).

Equation numbers are the paper's (Dunion & Albrecht, RLC 2024): eq. 1 cosine similarity,
eq. 2 InfoNCE, eq. 3 the shared loss L^S, eq. 4 the private loss L^P, eq. 5 L^MVD = L^S + L^P,
eq. 6 L = L^RL + L^MVD; appendix A: eq. 7 the critic loss L_Q, eq. 8 the actor loss L_π.
Every loss is *minimised* and is a mean over the batch.
Shapes: B batch, N cameras, D feature size, M negatives, A action size.
"""

# torch.nn.functional as `F`, as everywhere in torch code:
# ruff: noqa: N812

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

Similarity = Literal["cosine", "bilinear", "bilinear_normalised"]
Variant = Literal["paper", "reference"]


def _check(t: Tensor, dims: int, name: str, shape: str) -> None:
    assert t.dim() == dims, f"{name} must be {shape}, got {tuple(t.shape)}"


def info_nce(
    query_BD: Tensor,
    positive_BD: Tensor,
    negatives_BMD: Tensor,
    *,
    temperature: float = 0.1,
    similarity: Similarity = "cosine",
    weight: Tensor | None = None,
) -> Tensor:
    """-log of eq. 2 (the paper drops the minus sign), averaged over the batch.

    The logits are sim(q, k) / τ with sim (eq. 1 and the paper's bilinear ablation):
      `cosine`: q̂ᵀk̂, q̂ = q / |q| (eq. 1, the method);
      `bilinear`: qᵀWk on the raw vectors, W (D, D) the learned `weight`: CURL's similarity
        (Laskin et al. 2020, `CURL.compute_logits` in MishaLaskin/curl `curl_sac.py`), which the
        paper cites for its ablation. CURL divides by no temperature: temperature=1 gives its
        logits exactly (`MVDAux` passes 1, its docstring says why);
      `bilinear_normalised`: q̂ᵀWk̂ on unit vectors; W = I gives the cosine similarity.
    Unnormalised bilinear logits are unbounded. CURL subtracts each row's max before its
    cross-entropy only as a stabiliser (the loss is invariant to the shift); `logsumexp`
    subtracts the max itself, so this loss is as stable for any logits without it.
    Precision: fp32, like every loss here (the encoder heads end outside the bf16 autocast,
    `nets.linear_norm_tanh`, and the losses run outside it).
    """
    _check(query_BD, 2, "query", "(B, D)")
    _check(negatives_BMD, 3, "negatives", "(B, M, D)")
    assert positive_BD.shape == query_BD.shape, f"positive {positive_BD.shape} vs {query_BD.shape}"
    assert negatives_BMD.shape[0] == query_BD.shape[0], (
        f"negatives {tuple(negatives_BMD.shape)} vs query {tuple(query_BD.shape)}"
    )
    if similarity in ("cosine", "bilinear_normalised"):
        q = F.normalize(query_BD, dim=-1)
        k_pos = F.normalize(positive_BD, dim=-1)
        k_neg = F.normalize(negatives_BMD, dim=-1)
    elif similarity == "bilinear":
        q, k_pos, k_neg = query_BD, positive_BD, negatives_BMD
    else:
        raise ValueError(
            f"similarity={similarity!r}: allowed 'cosine', 'bilinear', 'bilinear_normalised'"
        )
    if similarity != "cosine":
        D = query_BD.shape[1]
        assert weight is not None, f"{similarity} similarity needs weight=W (D, D)"
        assert weight.shape == (D, D), (
            f"weight must be (D, D) = {(D, D)}, got {tuple(weight.shape)}"
        )
        q = q @ weight  # qᵀWk = (qᵀW) · k
    pos_B1 = (q * k_pos).sum(-1, keepdim=True)
    neg_BM = torch.einsum("bd,bmd->bm", q, k_neg)
    logits = torch.cat([pos_B1, neg_BM], dim=1) / temperature
    # The positive is column 0: CE(logits, 0) = -log softmax(logits)[0].
    return (torch.logsumexp(logits, dim=1) - logits[:, 0]).mean()


def in_batch_negatives(keys_BD: Tensor) -> Tensor:
    """(B, B-1, D): for each row b the keys of every other batch item b' != b (t' != t in eq. 3)."""
    B = keys_BD.shape[0]
    rows = torch.arange(B, device=keys_BD.device).unsqueeze(1)
    shifts = torch.arange(1, B, device=keys_BD.device).unsqueeze(0)
    return keys_BD[(rows + shifts) % B]  # row b: b+1, ..., b+B-1 (mod B)


class MVDLoss(NamedTuple):
    total: Tensor
    """L^MVD = shared + private."""
    shared: Tensor
    """L^S (eq. 3)."""
    private: Tensor
    """L^P (eq. 4); 0 when there is no private representation (MVD-SharedOnly)."""


def mvd_loss(
    shared_BND: Tensor,
    private_BND: Tensor | None,
    next_private_BND: Tensor | None,
    *,
    variant: Variant = "paper",
    temperature: float = 0.1,
    positive_camera: int | None = None,
    shared_keys_BND: Tensor | None = None,
    private_keys_BND: Tensor | None = None,
    next_private_keys_BND: Tensor | None = None,
    shared_negatives: bool = True,
    private_negatives: bool = True,
    similarity: Similarity = "cosine",
    weight: Tensor | None = None,
) -> MVDLoss:
    """The MVD auxiliary loss L^MVD = L^S + L^P (eqs. 3-5) for N >= 2 cameras.

    Queries are `shared_BND` / `private_BND` (s_t, p_t); keys come from the `*_keys_BND` tensors,
    which default to the query-side tensors (the paper: the same encoders compute queries and
    keys; `next_private_BND` = p_{t+1} is then the private positive).

    variant="paper" (eqs. 3 and 4 as written):
      L^S = Σ_{ordered pairs q≠+} InfoNCE(s_t^q, s_t^+, {s_t'^+}_{t'≠t} ∪ {p_t^n}_{n=1..N}), one
            softmax over the union of the B-1 in-batch and N private negatives;
      L^P = Σ_q InfoNCE(p_t^q, p_{t+1}^q, {p_t^n}_{n≠q}).
      Sums, not means, over pairs and cameras: the equations sum and the text says "we sum the
      loss over each camera in a single update step".
    variant="reference" (what the official MVD code computes): one `positive_camera` +, the
      other cameras a are the queries and the result is the *mean* over them;
      L^S(a) = ½ [InfoNCE(s^a, s'^+, in-batch s'^+) + InfoNCE(s^a, s'^+, {p'^n}_{n=1..N})],
      L^P(a) = InfoNCE(p^a, p'^a_{t+1}, {p'^+}) (the positive camera's private part only).

    `shared_negatives=False` drops the in-batch shared negatives and `private_negatives=False`
    the private ones from L^S (the paper's two ablations; in the reference variant each removes
    one of the two averaged CEs). With `private_BND=None` (MVD-SharedOnly) L^P is 0 and the
    private negatives must be off. `similarity`, `weight` (W) and `temperature` are every
    InfoNCE's (see `info_nce`).
    """
    _check(shared_BND, 3, "shared", "(B, N, D)")
    B, N, D = shared_BND.shape
    assert N >= 2, f"the MVD loss needs >= 2 cameras, got shared {tuple(shared_BND.shape)}"
    if not (shared_negatives or private_negatives):
        raise ValueError("the shared loss needs shared or private negatives")
    if private_BND is None and private_negatives:
        raise ValueError("private_negatives=True needs private_BND")
    for name, t in (("private", private_BND), ("next_private", next_private_BND)):
        assert t is None or t.shape == shared_BND.shape, (
            f"{name} {tuple(t.shape) if t is not None else None} vs shared {(B, N, D)}"
        )
    s_key = shared_BND if shared_keys_BND is None else shared_keys_BND
    p_key = private_BND if private_keys_BND is None else private_keys_BND
    np_key = next_private_BND if next_private_keys_BND is None else next_private_keys_BND
    sim = {"temperature": temperature, "similarity": similarity, "weight": weight}
    zero = shared_BND.new_zeros(())

    def nce(q: Tensor, k: Tensor, negs: list[Tensor]) -> Tensor:
        return info_nce(q, k, torch.cat(negs, dim=1), **sim)  # type: ignore[arg-type]

    if variant == "paper":
        shared = zero
        for cq in range(N):
            for cp in range(N):
                if cq == cp:
                    continue
                negs = []
                if shared_negatives:
                    negs.append(in_batch_negatives(s_key[:, cp]))
                if private_negatives:
                    assert p_key is not None
                    negs.append(p_key)
                shared = shared + nce(shared_BND[:, cq], s_key[:, cp], negs)
        private = zero
        if private_BND is not None:
            assert p_key is not None and np_key is not None, "L^P needs p_{t+1}"
            for cq in range(N):
                others = [n for n in range(N) if n != cq]
                private = private + nce(private_BND[:, cq], np_key[:, cq], [p_key[:, others]])
        return MVDLoss(shared + private, shared, private)

    if variant != "reference":
        raise ValueError(f"variant={variant!r}: allowed 'paper', 'reference'")
    if positive_camera is None or not 0 <= positive_camera < N:
        raise ValueError(
            f"reference variant needs positive_camera in [0, {N}), got {positive_camera}"
        )
    cp = positive_camera
    queries = [a for a in range(N) if a != cp]
    shared, private = zero, zero
    for cq in queries:
        parts = []
        if shared_negatives:
            parts.append(nce(shared_BND[:, cq], s_key[:, cp], [in_batch_negatives(s_key[:, cp])]))
        if private_negatives:
            assert p_key is not None
            parts.append(nce(shared_BND[:, cq], s_key[:, cp], [p_key]))
        shared = shared + sum(parts, zero) / len(parts)
        if private_BND is not None:
            assert p_key is not None and np_key is not None, "L^P needs p_{t+1}"
            private = private + nce(private_BND[:, cq], np_key[:, cq], [p_key[:, [cp]]])
    shared, private = shared / len(queries), private / len(queries)
    return MVDLoss(shared + private, shared, private)


class VIBLoss(NamedTuple):
    total: Tensor
    """beta * kl."""
    kl: Tensor
    """KL(N(mu, std) || N(0, I)), summed over dims and bottlenecked cameras, batch mean."""


def vib_loss(mu_BKD: Tensor, log_std_BKD: Tensor, *, beta: float) -> VIBLoss:
    """Variational information bottleneck (Alemi et al. 2017) as used by Hsu et al. (2022).

    The K bottlenecked (third-person) cameras' representations are Gaussians N(mu, diag σ²);
    KL(N(mu, σ²) || N(0, I)) = ½ Σ (mu² + σ² - 1 - 2 log σ), summed over the D dims and the K
    cameras, averaged over the batch, and weighted by beta.
    """
    _check(mu_BKD, 3, "mu", "(B, K, D)")
    assert log_std_BKD.shape == mu_BKD.shape, f"log_std {log_std_BKD.shape} vs mu {mu_BKD.shape}"
    kl_B = 0.5 * (mu_BKD.pow(2) + (2 * log_std_BKD).exp() - 1.0 - 2 * log_std_BKD).sum((1, 2))
    kl = kl_B.mean()
    return VIBLoss(beta * kl, kl)


def critic_target(
    reward_B1: Tensor,
    not_done_B1: Tensor,
    target_q1_B1: Tensor,
    target_q2_B1: Tensor,
    next_log_pi_B1: Tensor,
    *,
    alpha: Tensor | float,
    discount: float,
) -> Tensor:
    """r + γ (1 - done) [min(Q̄1, Q̄2)(o', a') - α log π(a'|o')], a' ~ π(o') (the V̄ of eq. 7)."""
    for t in (reward_B1, not_done_B1, target_q1_B1, target_q2_B1, next_log_pi_B1):
        assert t.dim() == 2 and t.shape[1] == 1, (
            f"critic_target expects (B, 1), got {tuple(t.shape)}"
        )
    target_v = torch.min(target_q1_B1, target_q2_B1) - alpha * next_log_pi_B1
    return reward_B1 + not_done_B1 * discount * target_v


def critic_loss(q1_B1: Tensor, q2_B1: Tensor, target_B1: Tensor) -> Tensor:
    """L_Q (eq. 7) for both Q heads: MSE(Q1, y) + MSE(Q2, y), with y treated as a constant."""
    assert q1_B1.shape == q2_B1.shape == target_B1.shape, (
        f"q1 {q1_B1.shape} q2 {q2_B1.shape} target {target_B1.shape}"
    )
    y = target_B1.detach()
    return F.mse_loss(q1_B1, y) + F.mse_loss(q2_B1, y)


def actor_loss(log_pi_B1: Tensor, q1_B1: Tensor, q2_B1: Tensor, *, alpha: Tensor | float) -> Tensor:
    """L_π (eq. 8): E[α log π(a|o) - min(Q1, Q2)(o, a)], a ~ π(o) reparameterised, α a constant.

    Q is the online critic, as in SAC, SAC-AE, DrQ and the official MVD code; the paper's eq. 8
    writes the EMA critic Q̄."""
    assert log_pi_B1.shape == q1_B1.shape == q2_B1.shape, (
        f"log_pi {log_pi_B1.shape} q1 {q1_B1.shape} q2 {q2_B1.shape}"
    )
    a = alpha.detach() if isinstance(alpha, Tensor) else alpha
    return (a * log_pi_B1 - torch.min(q1_B1, q2_B1)).mean()


def alpha_loss(log_alpha: Tensor, log_pi_B1: Tensor, *, target_entropy: float) -> Tensor:
    """SAC's temperature loss E[α (-log π - H̄)] with log π constant (SAC-AE / DrQ form)."""
    return (log_alpha.exp() * (-log_pi_B1 - target_entropy).detach()).mean()


class ReconLoss(NamedTuple):
    total: Tensor
    """mse + latent_lambda * latent L2."""
    mse: Tensor


def reconstruction_loss(
    reconstruction: Tensor, target: Tensor, latent_BZ: Tensor, *, latent_lambda: float
) -> ReconLoss:
    """SAC-AE decoder loss: MSE(target, reconstruction) + λ · mean_b ½‖z_b‖² (latent L2)."""
    assert reconstruction.shape == target.shape, (
        f"reconstruction {tuple(reconstruction.shape)} vs target {tuple(target.shape)}"
    )
    mse = F.mse_loss(reconstruction.float(), target)
    latent = 0.5 * latent_BZ.pow(2).sum(-1).mean()
    return ReconLoss(mse + latent_lambda * latent, mse)


__all__ = [
    "MVDLoss",
    "ReconLoss",
    "VIBLoss",
    "actor_loss",
    "alpha_loss",
    "critic_loss",
    "critic_target",
    "in_batch_negatives",
    "info_nce",
    "mvd_loss",
    "reconstruction_loss",
    "vib_loss",
]
