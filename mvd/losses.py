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

from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from mvd.config import Similarity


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


def _check_mvd(
    s_BND: Tensor, others: dict[str, Tensor | None], shared_negatives: bool, private_negatives: bool
) -> int:
    """N (cameras) after the checks both MVD losses share."""
    _check(s_BND, 3, "s", "(B, N, D)")
    N = s_BND.shape[1]
    assert N >= 2, f"the MVD loss needs >= 2 cameras, got s {tuple(s_BND.shape)}"
    if not (shared_negatives or private_negatives):
        raise ValueError("the shared loss needs shared or private negatives")
    if others.get("p") is None and private_negatives:
        raise ValueError("private_negatives=True needs the private parts p")
    for name, t in others.items():
        assert t is None or t.shape == s_BND.shape, (
            f"{name} {tuple(t.shape)} vs s {tuple(s_BND.shape)}"
        )
    return N


def _nce(
    tau: float, similarity: Similarity, W: Tensor | None
) -> Callable[[Tensor, Tensor, list[Tensor]], Tensor]:
    """`info_nce(q, k, negatives)` with the MVD losses' τ, similarity and W, the negatives
    given as a list of (B, M_i, D) tensors (concatenated along M)."""

    def nce(q: Tensor, k: Tensor, negs: list[Tensor]) -> Tensor:
        return info_nce(
            q, k, torch.cat(negs, dim=1), temperature=tau, similarity=similarity, weight=W
        )

    return nce


def mvd_loss_paper(
    s_BND: Tensor,
    p_BND: Tensor | None,
    p_next_BND: Tensor | None,
    *,
    tau: float = 0.1,
    shared_negatives: bool = True,
    private_negatives: bool = True,
    similarity: Similarity = "cosine",
    W: Tensor | None = None,
) -> MVDLoss:
    """L^MVD = L^S + L^P as the paper writes it (eqs. 3-5), for N >= 2 cameras:

      L^S = Σ_{ordered pairs q≠+} InfoNCE(s_t^q, s_t^+, {s_t'^+}_{t'≠t} ∪ {p_t^n}_{n=1..N}),
            one softmax over the union of the B-1 in-batch and the N private negatives;
      L^P = Σ_q InfoNCE(p_t^q, p_{t+1}^q, {p_t^n}_{n≠q}).

    s_t = `s_BND`, p_t = `p_BND`, p_{t+1} = `p_next_BND` (the same encoders compute queries and
    keys). Sums, not means, over pairs and cameras: the equations sum and the text says "we
    sum the loss over each camera in a single update step". `shared_negatives=False` drops the
    in-batch s_t'^+ and `private_negatives=False` the p_t^n from L^S (the paper's two
    ablations). With `p_BND=None` (MVD-SharedOnly) L^P is 0 and the private negatives must be
    off. `tau`, `similarity` and `W` are every InfoNCE's (see `info_nce`).
    """
    N = _check_mvd(s_BND, {"p": p_BND, "p_next": p_next_BND}, shared_negatives, private_negatives)
    zero = s_BND.new_zeros(())

    nce = _nce(tau, similarity, W)

    L_S = zero
    for q in range(N):
        for pos in range(N):
            if q == pos:
                continue
            negs = []
            if shared_negatives:
                negs.append(in_batch_negatives(s_BND[:, pos]))
            if private_negatives:
                assert p_BND is not None
                negs.append(p_BND)
            L_S = L_S + nce(s_BND[:, q], s_BND[:, pos], negs)
    L_P = zero
    if p_BND is not None:
        assert p_next_BND is not None, "L^P needs p_{t+1}"
        for q in range(N):
            others = [n for n in range(N) if n != q]
            L_P = L_P + nce(p_BND[:, q], p_next_BND[:, q], [p_BND[:, others]])
    return MVDLoss(L_S + L_P, L_S, L_P)


def mvd_loss_reference(
    s_BND: Tensor,
    p_BND: Tensor | None,
    s_key_BND: Tensor,
    p_key_BND: Tensor | None,
    p_next_key_BND: Tensor | None,
    *,
    positive: int,
    tau: float = 0.1,
    shared_negatives: bool = True,
    private_negatives: bool = True,
    similarity: Similarity = "cosine",
    W: Tensor | None = None,
) -> MVDLoss:
    """L^MVD as the official MVD code computes it: one positive camera + (`positive`), the other
    cameras a are the queries, and the result is the *mean* over them:

      L^S(a) = ½ [InfoNCE(s^a, s'^+, in-batch s'^+) + InfoNCE(s^a, s'^+, {p'^n}_{n=1..N})],
      L^P(a) = InfoNCE(p^a, p'^a_{t+1}, {p'^+}) (the positive camera's private part only),

    queries s, p from the online encoders (`s_BND`, `p_BND`), keys s', p', p'_{t+1} from the
    key (momentum) encoders (`s_key_BND`, `p_key_BND`, `p_next_key_BND`). Each ablation
    switch removes one of the two averaged cross-entropies of L^S; `p_BND=None`
    (MVD-SharedOnly) makes L^P 0 and needs `private_negatives=False`.
    """
    N = _check_mvd(
        s_BND,
        {"p": p_BND, "s_key": s_key_BND, "p_key": p_key_BND, "p_next_key": p_next_key_BND},
        shared_negatives,
        private_negatives,
    )
    if not 0 <= positive < N:
        raise ValueError(f"positive={positive}: allowed a camera index in [0, {N})")
    zero = s_BND.new_zeros(())

    nce = _nce(tau, similarity, W)

    queries = [a for a in range(N) if a != positive]
    L_S, L_P = zero, zero
    for a in queries:
        parts = []
        if shared_negatives:
            parts.append(
                nce(
                    s_BND[:, a],
                    s_key_BND[:, positive],
                    [in_batch_negatives(s_key_BND[:, positive])],
                )
            )
        if private_negatives:
            assert p_key_BND is not None
            parts.append(nce(s_BND[:, a], s_key_BND[:, positive], [p_key_BND]))
        L_S = L_S + sum(parts, zero) / len(parts)
        if p_BND is not None:
            assert p_key_BND is not None and p_next_key_BND is not None, "L^P needs p'_{t+1}"
            L_P = L_P + nce(p_BND[:, a], p_next_key_BND[:, a], [p_key_BND[:, [positive]]])
    L_S, L_P = L_S / len(queries), L_P / len(queries)
    return MVDLoss(L_S + L_P, L_S, L_P)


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
    "mvd_loss_paper",
    "mvd_loss_reference",
    "reconstruction_loss",
    "vib_loss",
]
