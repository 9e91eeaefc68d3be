"""Loss values by hand and against naive per-sample loops (mvd.losses)."""

from __future__ import annotations

import math

import pytest
import torch

from mvd.config import Similarity
from mvd.losses import (
    actor_loss,
    alpha_loss,
    critic_loss,
    critic_target,
    in_batch_negatives,
    info_nce,
    mvd_loss_paper,
    mvd_loss_reference,
    reconstruction_loss,
    vib_loss,
)

# -- InfoNCE (eq. 2) by hand ----------------------------------------------------------------------

# Two queries in 2-D, one negative each, τ = 0.5:
#   row 1: q = (1, 0), k+ = (1, 0), k- = (0, 1): cos = 1, 0      -> logits (2, 0)
#          loss = -log(e^2 / (e^2 + e^0)) = log(1 + e^-2) = 0.1269280110
#   row 2: q = (0, 1), k+ = (1, 1), k- = (1, 0): cos = 1/√2, 0   -> logits (1.4142136, 0)
#          loss = log(1 + e^-1.4142136) = 0.2176217216
#   mean = 0.1722748663
Q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
K_POS = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
K_NEG = torch.tensor([[[0.0, 1.0]], [[1.0, 0.0]]])


def test_info_nce_cosine_by_hand() -> None:
    got = info_nce(Q, K_POS, K_NEG, temperature=0.5)
    assert got.item() == pytest.approx(0.1722748663, abs=1e-7)


def test_info_nce_scale_invariant_for_cosine() -> None:
    got = info_nce(3 * Q, 0.5 * K_POS, 7 * K_NEG, temperature=0.5)
    assert got.item() == pytest.approx(0.1722748663, abs=1e-6)


# CURL's bilinear qᵀWk on the raw vectors, τ = 1, W = [[1, 2], [0, 1]] (not symmetric: checks
# qᵀWk, not kᵀWq = qᵀWᵀk):
#   row 1: qᵀW = (1, 2): k+ = (1, 0) -> 1, k- = (0, 1) -> 2     -> logits (1, 2)
#          loss = -1 + log(e^1 + e^2) = log(1 + e^1) = 1.3132616875
#   row 2: qᵀW = (0, 1): k+ = (1, 1) -> 1, k- = (1, 0) -> 0     -> logits (1, 0)
#          loss = log(1 + e^-1) = 0.3132616875
#   mean = 0.8132616875; with 2q every logit doubles (no normalisation): rows (2, 4) and (2, 0),
#   log(1 + e^2) = 2.1269280110 and log(1 + e^-2) = 0.1269280110, mean 1.1269280110.
W_CURL = torch.tensor([[1.0, 2.0], [0.0, 1.0]])


def test_info_nce_bilinear_by_hand() -> None:
    got = info_nce(Q, K_POS, K_NEG, temperature=1.0, similarity="bilinear", weight=W_CURL)
    assert got.item() == pytest.approx(0.8132616875, abs=1e-7)
    twice = info_nce(2 * Q, K_POS, K_NEG, temperature=1.0, similarity="bilinear", weight=W_CURL)
    assert twice.item() == pytest.approx(1.1269280110, abs=1e-7)


def _curl_loss(z_a: torch.Tensor, z_pos: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """CURL's `compute_logits` + `nn.CrossEntropyLoss` (MishaLaskin/curl, curl_sac.py)."""
    Wz = torch.matmul(W, z_pos.T)  # (z_dim, B)
    logits = torch.matmul(z_a, Wz)  # (B, B)
    logits = logits - torch.max(logits, 1)[0][:, None]
    return torch.nn.functional.cross_entropy(logits, torch.arange(logits.shape[0]))


@pytest.mark.parametrize("scale", [1.0, 100.0])
def test_info_nce_bilinear_is_curls_loss(scale: float) -> None:
    """In-batch negatives: CURL's (B, B) logits; at scale 100 the logits are ~1e4, where a
    softmax without the max shift would overflow: logsumexp needs no explicit shift."""
    g = torch.Generator().manual_seed(0)
    z_a, z_pos = scale * torch.randn(6, 4, generator=g), scale * torch.randn(6, 4, generator=g)
    W = torch.rand(4, 4, generator=g)
    ours = info_nce(
        z_a, z_pos, in_batch_negatives(z_pos), temperature=1.0, similarity="bilinear", weight=W
    )
    curl = _curl_loss(z_a, z_pos, W)
    assert torch.isfinite(ours)
    assert ours.item() == pytest.approx(curl.item(), rel=1e-5)


def test_info_nce_bilinear_normalised_by_hand() -> None:
    # On unit vectors, W = diag(2, 1): row 1 q̂ᵀW = (2, 0) -> logits (4, 0) -> log(1 + e^-4)
    # = 0.0181499279; row 2 q̂ᵀW = (0, 1) -> unchanged 0.2176217216; mean = 0.1178858247.
    W = torch.tensor([[2.0, 0.0], [0.0, 1.0]])
    sim: Similarity = "bilinear_normalised"
    got = info_nce(Q, K_POS, K_NEG, temperature=0.5, similarity=sim, weight=W)
    assert got.item() == pytest.approx(0.1178858247, abs=1e-7)
    eye = info_nce(Q, K_POS, K_NEG, temperature=0.5, similarity=sim, weight=torch.eye(2))
    assert eye.item() == pytest.approx(0.1722748663, abs=1e-7)  # = cosine


@pytest.mark.parametrize("similarity", ["bilinear", "bilinear_normalised"])
def test_info_nce_needs_a_d_by_d_weight(similarity: Similarity) -> None:
    with pytest.raises(AssertionError, match="weight"):
        info_nce(Q, K_POS, K_NEG, similarity=similarity)
    with pytest.raises(AssertionError, match="weight"):
        info_nce(Q, K_POS, K_NEG, similarity=similarity, weight=torch.eye(3))


def test_info_nce_rejects_an_unknown_similarity() -> None:
    with pytest.raises(ValueError, match="bilinear_normalised"):
        info_nce(Q, K_POS, K_NEG, similarity="l2")  # type: ignore[arg-type]


def test_in_batch_negatives_excludes_self() -> None:
    keys = torch.arange(4.0).view(4, 1)
    negs = in_batch_negatives(keys)
    assert negs.shape == (4, 3, 1)
    for b in range(4):
        assert sorted(negs[b, :, 0].tolist()) == [float(x) for x in range(4) if x != b]


# -- MVD (eqs. 3-5) against a per-sample python loop ----------------------------------------------


def _cos(
    a: list[float], b: list[float], W: list[list[float]] | None = None, unit: bool = True
) -> float:
    """q̂ᵀk̂ (W None), q̂ᵀWk̂, or qᵀWk with unit=False."""
    if unit:
        na = math.sqrt(sum(x * x for x in a))
        nb = math.sqrt(sum(x * x for x in b))
        a = [x / na for x in a]
        b = [x / nb for x in b]
    if W is not None:
        a = [sum(a[i] * W[i][j] for i in range(len(a))) for j in range(len(a))]
    return sum(x * y for x, y in zip(a, b, strict=True))


def _nce(q, pos, negs, tau: float, W=None, unit: bool = True) -> float:
    logits = [_cos(q, pos, W, unit) / tau] + [_cos(q, n, W, unit) / tau for n in negs]
    return -logits[0] + math.log(sum(math.exp(x) for x in logits))


def _naive_paper(s, p, pn, *, tau, shared_neg=True, private_neg=True, W=None, unit=True):
    B, N = len(s), len(s[0])
    shared = 0.0
    for cq in range(N):
        for cp in range(N):
            if cq == cp:
                continue
            total = 0.0
            for b in range(B):
                negs = []
                if shared_neg:
                    negs += [s[b2][cp] for b2 in range(B) if b2 != b]
                if private_neg:
                    negs += [p[b][n] for n in range(N)]
                total += _nce(s[b][cq], s[b][cp], negs, tau, W, unit)
            shared += total / B
    private = 0.0
    for cq in range(N):
        total = 0.0
        for b in range(B):
            negs = [p[b][n] for n in range(N) if n != cq]
            total += _nce(p[b][cq], pn[b][cq], negs, tau, W, unit)
        private += total / B
    return shared, private


def _naive_reference(s, p, sk, pk, pnk, pos, *, tau, shared_neg=True, private_neg=True):
    B, N = len(s), len(s[0])
    queries = [a for a in range(N) if a != pos]
    shared = private = 0.0
    for a in queries:
        inb = (
            sum(
                _nce(s[b][a], sk[b][pos], [sk[b2][pos] for b2 in range(B) if b2 != b], tau)
                for b in range(B)
            )
            / B
        )
        priv = sum(_nce(s[b][a], sk[b][pos], pk[b], tau) for b in range(B)) / B
        parts = ([inb] if shared_neg else []) + ([priv] if private_neg else [])
        shared += sum(parts) / len(parts)
        private += sum(_nce(p[b][a], pnk[b][a], [pk[b][pos]], tau) for b in range(B)) / B
    return shared / len(queries), private / len(queries)


@pytest.fixture
def feats() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(5)
    names = ("s", "p", "pn", "sk", "pk", "pnk")
    return {n: torch.randn(4, 3, 5, generator=g, dtype=torch.float64) for n in names}


@pytest.mark.parametrize(
    ("shared_neg", "private_neg"), [(True, True), (False, True), (True, False)]
)
def test_mvd_paper_matches_naive_loop(feats, shared_neg: bool, private_neg: bool) -> None:
    f = feats
    out = mvd_loss_paper(
        f["s"],
        f["p"],
        f["pn"],
        tau=0.1,
        shared_negatives=shared_neg,
        private_negatives=private_neg,
    )
    sh, pr = _naive_paper(
        f["s"].tolist(),
        f["p"].tolist(),
        f["pn"].tolist(),
        tau=0.1,
        shared_neg=shared_neg,
        private_neg=private_neg,
    )
    assert out.shared.item() == pytest.approx(sh, rel=1e-9)
    assert out.private.item() == pytest.approx(pr, rel=1e-9)
    assert out.total.item() == pytest.approx(sh + pr, rel=1e-9)


@pytest.mark.parametrize(
    ("similarity", "tau"), [("bilinear", 1.0), ("bilinear", 0.1), ("bilinear_normalised", 0.1)]
)
def test_mvd_paper_bilinear_matches_naive_loop(feats, similarity: Similarity, tau: float) -> None:
    f = feats
    W = torch.eye(5, dtype=torch.float64) + 0.3 * torch.randn(
        5, 5, generator=torch.Generator().manual_seed(1), dtype=torch.float64
    )
    out = mvd_loss_paper(f["s"], f["p"], f["pn"], tau=tau, similarity=similarity, W=W)
    sh, pr = _naive_paper(
        f["s"].tolist(),
        f["p"].tolist(),
        f["pn"].tolist(),
        tau=tau,
        W=W.tolist(),
        unit=similarity == "bilinear_normalised",
    )
    assert out.shared.item() == pytest.approx(sh, rel=1e-9)
    assert out.private.item() == pytest.approx(pr, rel=1e-9)


@pytest.mark.parametrize(
    ("shared_neg", "private_neg"), [(True, True), (False, True), (True, False)]
)
@pytest.mark.parametrize("positive", [0, 2])
def test_mvd_reference_matches_naive_loop(feats, positive, shared_neg, private_neg) -> None:
    f = feats
    out = mvd_loss_reference(
        f["s"],
        f["p"],
        f["sk"],
        f["pk"],
        f["pnk"],
        positive=positive,
        shared_negatives=shared_neg,
        private_negatives=private_neg,
    )
    s, p, sk, pk, pnk = (f[n].tolist() for n in ("s", "p", "sk", "pk", "pnk"))
    sh, pr = _naive_reference(
        s,
        p,
        sk,
        pk,
        pnk,
        positive,
        tau=0.1,
        shared_neg=shared_neg,
        private_neg=private_neg,
    )
    assert out.shared.item() == pytest.approx(sh, rel=1e-9)
    assert out.private.item() == pytest.approx(pr, rel=1e-9)


def test_ablation_switches_change_only_the_shared_term(feats) -> None:
    f = feats
    full = mvd_loss_paper(f["s"], f["p"], f["pn"])
    no_shared = mvd_loss_paper(f["s"], f["p"], f["pn"], shared_negatives=False)
    no_private = mvd_loss_paper(f["s"], f["p"], f["pn"], private_negatives=False)
    for ablated in (no_shared, no_private):
        assert ablated.private.item() == full.private.item()
        assert ablated.shared.item() != full.shared.item()
        # Fewer negatives in the denominator can only lower the loss.
        assert ablated.shared.item() < full.shared.item()
    # Moving the private parts changes the full shared loss but not the no-private-negatives one.
    p2 = f["p"] + 1.0
    moved = mvd_loss_paper(f["s"], p2, f["pn"], private_negatives=False)
    assert moved.shared.item() == pytest.approx(no_private.shared.item(), rel=1e-12)
    assert mvd_loss_paper(f["s"], p2, f["pn"]).shared.item() != pytest.approx(full.shared.item())

    # Without shared negatives the batch items do not interact: the loss is the mean of the
    # one-sample losses; with them it is not.
    def per_sample(shared_negatives: bool = True, private_negatives: bool = True) -> float:
        one = [
            mvd_loss_paper(
                f["s"][b : b + 1],
                f["p"][b : b + 1],
                f["pn"][b : b + 1],
                shared_negatives=shared_negatives,
                private_negatives=private_negatives,
            )
            for b in range(4)
        ]
        return sum(o.shared.item() for o in one) / 4

    assert per_sample(shared_negatives=False) == pytest.approx(no_shared.shared.item(), rel=1e-12)
    assert per_sample(private_negatives=True) != pytest.approx(full.shared.item())


def test_the_variants_agree_where_they_should(feats) -> None:
    """Keys equal to the queries, N = 2, private negatives only: the paper's L^S sums its two
    ordered pairs (q, +); the reference's, with positive camera +, is the one pair (other, +):
    over both choices of + they are the same sum."""
    s2, p2, pn2 = (feats[n][:, :2] for n in ("s", "p", "pn"))
    ref = [
        mvd_loss_reference(s2, p2, s2, p2, pn2, positive=pos, shared_negatives=False).shared
        for pos in (0, 1)
    ]
    paper = mvd_loss_paper(s2, p2, pn2, shared_negatives=False).shared
    assert (ref[0] + ref[1]).item() == pytest.approx(paper.item(), rel=1e-12)
    with pytest.raises(ValueError, match="positive=2: allowed a camera index in"):
        mvd_loss_reference(s2, p2, s2, p2, pn2, positive=2)


def test_mvd_shared_only_has_no_private_term(feats) -> None:
    f = feats
    out = mvd_loss_paper(f["s"], None, None, private_negatives=False)
    assert out.private.item() == 0.0
    sh, _ = _naive_paper(
        f["s"].tolist(), f["p"].tolist(), f["pn"].tolist(), tau=0.1, private_neg=False
    )
    assert out.shared.item() == pytest.approx(sh, rel=1e-9)
    with pytest.raises(ValueError):
        mvd_loss_paper(f["s"], None, None)  # private negatives need private parts


def test_mvd_rejects_bad_arguments(feats) -> None:
    f = feats
    with pytest.raises(ValueError):
        mvd_loss_paper(f["s"], f["p"], f["pn"], shared_negatives=False, private_negatives=False)
    with pytest.raises(ValueError, match="needs the private parts"):
        mvd_loss_reference(f["s"], None, f["sk"], None, None, positive=0)
    with pytest.raises(AssertionError):
        mvd_loss_paper(f["s"][:, :1], f["p"][:, :1], f["pn"][:, :1])  # one camera


# -- VIB and SAC ----------------------------------------------------------------------------------


def test_vib_kl_by_hand() -> None:
    zero = torch.zeros(2, 1, 3)
    assert vib_loss(zero, zero, beta=1.0).kl.item() == 0.0
    # mu = 1, σ = 1: ½ (1 + 1 - 1 - 0) = 0.5 per dim; 3 dims -> 1.5; mu = 0, σ = e: ½(e² - 3)
    mu = torch.ones(2, 1, 3)
    assert vib_loss(mu, zero, beta=1.0).kl.item() == pytest.approx(1.5)
    one = torch.ones(1, 1, 1)
    assert vib_loss(0 * one, one, beta=1.0).kl.item() == pytest.approx(0.5 * (math.e**2 - 3))
    assert vib_loss(mu, zero, beta=1e-2).total.item() == pytest.approx(0.015)


def test_sac_losses_by_hand() -> None:
    r, nd = torch.tensor([[1.0], [0.5]]), torch.tensor([[1.0], [0.0]])
    tq1, tq2 = torch.tensor([[2.0], [3.0]]), torch.tensor([[4.0], [1.0]])
    logpi = torch.tensor([[-1.0], [0.0]])
    # y = r + γ nd (min(tq1, tq2) - α logπ): row 1 = 1 + 0.9 (2 + 0.1) = 2.89; row 2 = 0.5
    y = critic_target(r, nd, tq1, tq2, logpi, alpha=0.1, discount=0.9)
    assert y.flatten().tolist() == pytest.approx([2.89, 0.5])
    q1, q2 = torch.tensor([[3.0], [0.5]]), torch.tensor([[2.89], [1.5]])
    # MSE(q1, y) = (0.11² + 0) / 2; MSE(q2, y) = (0 + 1) / 2
    assert critic_loss(q1, q2, y).item() == pytest.approx(0.11**2 / 2 + 0.5)
    # actor: mean(α logπ - min(q1, q2)) = ((−0.1 − 2.89) + (0 − 0.5)) / 2
    assert actor_loss(logpi, q1, q2, alpha=0.1).item() == pytest.approx((-2.99 - 0.5) / 2)
    # alpha: mean(α (−logπ − H̄)), H̄ = −2: α = 0.5 -> 0.5 ((1 + 2) + (0 + 2)) / 2 = 1.25
    la = torch.tensor(math.log(0.5), requires_grad=True)
    loss = alpha_loss(la, logpi, target_entropy=-2.0)
    assert loss.item() == pytest.approx(1.25)
    loss.backward()
    assert la.grad is not None and la.grad.item() == pytest.approx(1.25)  # d/dlogα α x = α x


def test_critic_loss_treats_target_as_constant() -> None:
    q = torch.zeros(3, 1, requires_grad=True)
    y = torch.ones(3, 1, requires_grad=True)
    critic_loss(q, q, y).backward()
    assert y.grad is None


def test_reconstruction_loss_by_hand() -> None:
    rec, target = torch.zeros(1, 1, 2, 2), torch.full((1, 1, 2, 2), 0.5)
    latent = torch.tensor([[3.0, 4.0]])  # ½‖z‖² = 12.5
    out = reconstruction_loss(rec, target, latent, latent_lambda=0.01)
    assert out.mse.item() == pytest.approx(0.25)
    assert out.total.item() == pytest.approx(0.25 + 0.125)
