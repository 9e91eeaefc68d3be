"""The learner's algorithm object: `update(batch) -> UpdateStats`, `act`, state, broadcast weights.

One update, in paper order (DrQ-v2's `update` shape). Equation numbers are the paper's
(sim 1, InfoNCE 2, L^S 3, L^P 4, L^MVD 5, L = L^RL + L^MVD 6, L_Q 7, L_π 8):
  1. augment (DrQ: random shifts; SAC-AE: none) and draw the per-sample cameras (i, j);
  2. encode each camera ONCE: online encoders on o_t (with gradient), online and target
     encoders on o_{t+1} (no gradient), plus what the auxiliary loss needs (online p_{t+1} with
     gradient for the paper's L^P, EMA keys for the reference variant); every loss below reuses
     these features (the official code re-encodes the batch in each loss: ~3x the conv work);
  3. L_Q (eq. 7), the target from the target critic on the target encoders' features;
  4. the auxiliary loss (L^MVD, eqs. 3-5; VIB's KL) and 5. the reconstruction L_rec (SAC-AE) on
     the same features.
  Which optimiser steps which loss (SAC-AE's and the official code's structure; each Adam
  normalises its own loss's gradient, so no loss vanishes inside another's step):
     - "critic" Adam (critic + encoders) steps L_Q, plus L^MVD in the paper variant (eq. 6
       sums them) and VIB's β·KL;
     - "encoder" Adam (encoders, lr `lr`) and "decoder" Adam (decoder, weight decay
       `decoder_weight_decay`) step L_rec, every `decoder_update_every` updates;
     - "aux" Adam (encoders + the bilinear W; reference variant only) steps L^MVD every
       `mvd.update_every` updates, after the targets, as the official code;
     every gradient is taken at the same parameters θ_t, from the one encoding, before any
     step (the official code re-encodes the batch after the critic step for the decoder and
     the MVD loss: its gradients are taken one Adam step later; Adam steps are additive, so
     the order of the steps themselves does not matter);
  6. every `actor_update_every`: the "actor" Adam steps L_π (eq. 8) on detached features
     against the just-updated critic, then the "alpha" Adam steps α's loss. With an own actor
     head (`agent.actor_head`, single camera: SAC-AE's and the official baseline's actor) the
     actor reads that head on the detached convs and the actor Adam steps the head too; Q in
     L_π reads the critic's z. L_π uses the
     online critic Q (usual SAC practice, and the official code) where the paper writes Q̄;
  7. every `target_update_every`: Polyak of the target critic (τ_Q) and encoders (τ_enc).

Mixed precision (where `agent.precision` resolves to bfloat16: `mvd.kernels.resolve_precision`):
a bf16 autocast covers the conv encoders and the decoder; the MLP heads (Q values in bf16 would
be quantised to ~0.25 at |Q| ~ 50) and all losses are fp32.
"""

# Shape-suffixed field names (z_shared_BND: batch B, cameras N, features D):
# ruff: noqa: N815

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from mvd.agents.aux import Auxiliary, AuxInputs, AuxOutput, make_auxiliary
from mvd.agents.base import BaseAlgorithm
from mvd.agents.drq import DrQ
from mvd.agents.policy import Obs, act_with, build_actor, policy_tensors
from mvd.agents.representation import Features, Representation, make_representation
from mvd.agents.sac_ae import SacAE
from mvd.agents.seeding import derive_seeds
from mvd.agents.state import TrainingState
from mvd.agents.stats import LossTerms, UpdateStats
from mvd.config import AgentConfig, ConfigError
from mvd.kernels import conv_input, resolve_precision
from mvd.losses import ReconLoss, actor_loss, alpha_loss, critic_loss, critic_target
from mvd.nets import Critic, Encoder, init_weights
from mvd.types import Batch, ObsSpec

_NAN = float("nan")


@dataclass(frozen=True)
class _Forward:
    critic_loss: Tensor
    q1: Tensor
    q2: Tensor
    target_q: Tensor
    aux: AuxOutput | None
    recon: ReconLoss | None
    z_actor_BZ: Tensor
    """The actor's input (z ++ proprio) of the unaugmented / first view of o_t: the critic's z
    detached, or the actor's own head (gradient into that head only)."""
    z_critic_BZ: Tensor
    """The critic's input for the same samples, detached (L_π's Q(z, a))."""


def make_base(cfg: AgentConfig) -> BaseAlgorithm:
    if cfg.base == "sac_ae":
        return SacAE(latent_lambda=cfg.decoder_latent_lambda)
    return DrQ(pad=cfg.drq_pad, k=cfg.drq_k, m=cfg.drq_m)


def _check_config(cfg: AgentConfig, spec: ObsSpec) -> None:
    n = len(spec.cameras)
    if cfg.method == "single" and n != 1:
        raise ConfigError(f"agent.method='single' needs exactly one camera, spec has {n}")
    if cfg.method != "single" and n < 2:
        raise ConfigError(f"agent.method={cfg.method!r} needs >= 2 cameras, spec has {n}")
    if cfg.method == "mvd_shared_only" and not cfg.mvd.shared_negatives:
        raise ConfigError(
            "agent.mvd.shared_negatives=False is invalid for mvd_shared_only: it has no private "
            "negatives, so the shared loss would have no negative at all"
        )
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("agent.device='cuda' is invalid: no CUDA device is available")


def _adam(params: Sequence[Tensor], **kw: Any) -> torch.optim.Adam:
    return torch.optim.Adam(list(params), fused=True, **kw)


def _params(*mods: nn.Module | None) -> list[nn.Parameter]:
    return [p for m in mods if m is not None for p in m.parameters()]


def _without(params: list[nn.Parameter], *mods: nn.Module) -> list[nn.Parameter]:
    drop = {id(p) for m in mods for p in m.parameters()}
    return [p for p in params if id(p) not in drop]


def _step_with(
    opt: torch.optim.Optimizer,
    params: Sequence[Tensor],
    grads: Sequence[Tensor | None],
    name: str,
) -> None:
    """Step `opt` with precomputed gradients of its own loss; its parameters must be among
    `params` (the others' .grad are left alone)."""
    owned = {id(p) for group in opt.param_groups for p in group["params"]}
    given = {id(p): g for p, g in zip(params, grads, strict=True)}
    assert owned <= set(given), f"optimiser {name!r} has parameters without a gradient slot"
    for group in opt.param_groups:
        for p in group["params"]:
            p.grad = given[id(p)]
    opt.step()
    opt.zero_grad(set_to_none=True)


@torch.no_grad()
def _polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target <- (1 - τ) target + τ online."""
    tp: list[Tensor] = list(target.parameters())
    op: list[Tensor] = list(online.parameters())
    torch._foreach_lerp_(tp, op, tau)


class Agent:
    """SAC-AE / DrQ with an auxiliary strategy; see the module docstring for one update."""

    def __init__(self, cfg: AgentConfig, spec: ObsSpec, *, seed: int) -> None:
        _check_config(cfg, spec)
        self.cfg = cfg
        self.spec = spec
        self.device = torch.device(cfg.device)
        self.precision = resolve_precision(cfg.precision, self.device)
        """The autocast dtype (`agent.precision`, 'auto' resolved for this device)."""
        self.rep: Representation = make_representation(cfg, spec)
        self.base: BaseAlgorithm = make_base(cfg)
        self.aux: Auxiliary = make_auxiliary(cfg)
        self.target_entropy = -float(spec.action_dim)
        self.state = self._build_state(seed)

    # -- construction ----------------------------------------------------------------------------
    def _build_state(self, seed: int) -> TrainingState:
        cfg, spec, dev = self.cfg, self.spec, self.device
        seeds = derive_seeds(seed)
        init = torch.Generator().manual_seed(seeds.init)
        cl = cfg.channels_last
        with torch.random.fork_rng(devices=[]):  # module constructors draw from the global RNG
            # Same construction order as `Policy`: equal seeds give equal initial policies.
            encoders = self.rep.build(channels_last=cl)
            init_weights(encoders, init)
            actor = build_actor(cfg, spec, self.rep)
            init_weights(actor, init)
            critic = Critic(self.rep.z_dim + spec.proprio_dim, spec.action_dim, cfg.hidden_dim)
            init_weights(critic, init)
            first_encoder = next(m for m in encoders.modules() if isinstance(m, Encoder))
            decoder = self.base.build_decoder(
                self.rep.decoder_in_dim, first_encoder, channels_last=cl
            )
            if decoder is not None:
                init_weights(decoder, init)
            aux = self.aux.build()
            if aux is not None:  # the bilinear W: drawn from the seed's generator, built last
                init_weights(aux, init)
        for m in (encoders, actor, critic, decoder, aux):
            if m is not None:
                m.to(dev)
        target_encoders = copy.deepcopy(encoders).requires_grad_(False)
        critic_target = copy.deepcopy(critic).requires_grad_(False)
        key_encoders = None
        if self.aux.needs_keys and cfg.mvd.key_tau != cfg.encoder_tau:
            key_encoders = copy.deepcopy(encoders).requires_grad_(False)
        log_alpha = torch.tensor(math.log(cfg.init_temperature), device=dev).requires_grad_(True)

        # The actor's own encoder head (single camera) is the actor Adam's, no other's.
        actor_heads = self.rep.actor_modules(encoders)
        enc = _without(_params(encoders), *actor_heads)
        joint = _params(critic) + enc + ([] if self.aux.separate_optimizer else _params(aux))
        optimizers: dict[str, torch.optim.Optimizer] = {
            "critic": _adam(joint, lr=cfg.lr),
            "actor": _adam(_params(actor, *actor_heads), lr=cfg.lr),
            "alpha": _adam([log_alpha], lr=cfg.alpha_lr, betas=cfg.alpha_betas),
        }
        if decoder is not None:
            # SAC-AE: the reconstruction has its own encoder Adam (not the critic's).
            optimizers["encoder"] = _adam(enc, lr=cfg.lr)
            optimizers["decoder"] = _adam(
                _params(decoder), lr=cfg.lr, weight_decay=cfg.decoder_weight_decay
            )
        if self.aux.separate_optimizer:
            optimizers["aux"] = _adam(enc + _params(aux), lr=cfg.lr, betas=(0.9, 0.999))
        return TrainingState(
            encoders=encoders,
            target_encoders=target_encoders,
            critic=critic,
            critic_target=critic_target,
            actor=actor,
            log_alpha=log_alpha,
            update_generator=torch.Generator(dev).manual_seed(seeds.update),
            act_generator=torch.Generator(dev).manual_seed(seeds.act),
            optimizers=optimizers,
            decoder=decoder,
            aux=aux,
            key_encoders=key_encoders,
        )

    # -- public API ------------------------------------------------------------------------------
    @property
    def step(self) -> int:
        """Updates done so far."""
        return self.state.step

    def update(self, batch: Batch) -> UpdateStats:
        """One gradient update on `batch` (see the module docstring for the order)."""
        st, cfg = self.state, self.cfg
        step, opt = st.step, st.optimizers
        do_actor = step % cfg.actor_update_every == 0
        fwd = self._forward(batch, step=step)

        # Every gradient at θ_t, from the one encoding, before any optimiser steps.
        enc_params = _without(_params(st.encoders), *self.rep.actor_modules(st.encoders))
        rec_grads: list[Tensor | None] | None = None
        if fwd.recon is not None:  # L_rec -> encoder and decoder Adams
            rec_params = enc_params + _params(st.decoder)
            rec_grads = list(
                torch.autograd.grad(
                    fwd.recon.total, rec_params, retain_graph=True, allow_unused=True
                )
            )
        aux_grads: list[Tensor | None] | None = None
        aux_params = enc_params + _params(st.aux)
        loss = fwd.critic_loss  # L_Q (eq. 7) ...
        if fwd.aux is not None:
            if self.aux.separate_optimizer:  # reference: its own Adam, stepped after the targets
                aux_grads = list(
                    torch.autograd.grad(
                        fwd.aux.loss, aux_params, retain_graph=True, allow_unused=True
                    )
                )
            else:  # ... + L^MVD (eq. 6) or VIB's β·KL: one Adam over critic + encoders
                loss = loss + fwd.aux.loss
        opt["critic"].zero_grad(set_to_none=True)
        loss.backward()
        opt["critic"].step()
        if rec_grads is not None:
            _step_with(opt["encoder"], rec_params, rec_grads, "encoder")
            _step_with(opt["decoder"], rec_params, rec_grads, "decoder")

        nan = torch.full((), _NAN, device=self.device)
        a_loss, al_loss, entropy = nan, nan, nan
        if do_actor:
            a_loss, al_loss, entropy = self._actor_and_alpha_step(fwd.z_actor_BZ, fwd.z_critic_BZ)
        if step % cfg.target_update_every == 0:
            self._update_targets()
        if aux_grads is not None:
            _step_with(opt["aux"], aux_params, aux_grads, "aux")
        st.step += 1

        aux = fwd.aux
        return UpdateStats(
            critic_loss=fwd.critic_loss.detach(),
            actor_loss=a_loss,
            alpha_loss=al_loss,
            alpha=st.log_alpha.detach().exp(),
            entropy=entropy,
            q1=fwd.q1,
            q2=fwd.q2,
            target_q=fwd.target_q,
            aux_loss=nan if aux is None else aux.loss.detach(),
            mvd_shared=_or_nan(None if aux is None else aux.mvd_shared, nan),
            mvd_private=_or_nan(None if aux is None else aux.mvd_private, nan),
            recon_loss=nan if fwd.recon is None else fwd.recon.mse.detach(),
            vib_kl=_or_nan(None if aux is None else aux.vib_kl, nan),
        )

    def loss_terms(self, batch: Batch) -> LossTerms:
        """All losses of an update on `batch` with their graphs, nothing stepped (for tests).

        Consumes the update generator like an update does.
        """
        fwd = self._forward(batch, step=self.state.step, force_all=True)
        out = self.state.actor.sample(fwd.z_actor_BZ, self.state.update_generator)
        q1, q2 = self.state.critic(fwd.z_critic_BZ, out.action_BA)
        alpha = self.state.log_alpha.exp()
        return LossTerms(
            critic=fwd.critic_loss,
            actor=actor_loss(out.log_pi_B1, q1, q2, alpha=alpha),
            alpha=alpha_loss(
                self.state.log_alpha, out.log_pi_B1, target_entropy=self.target_entropy
            ),
            aux=fwd.aux,
            recon=fwd.recon,
        )

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by role (for gradient-flow tests and parameter counts); "encoders" are
        the critic's, "actor_head" the actor's own encoder head (single camera)."""
        st = self.state
        heads = self.rep.actor_modules(st.encoders)
        groups = {
            "encoders": _without(_params(st.encoders), *heads),
            "actor_head": _params(*heads),
            "target_encoders": _params(st.target_encoders),
            "critic": _params(st.critic),
            "critic_target": _params(st.critic_target),
            "actor": _params(st.actor),
            "decoder": _params(st.decoder),
            "aux": _params(st.aux),
            "key_encoders": _params(st.key_encoders),
        }
        groups["log_alpha"] = [st.log_alpha]  # type: ignore[list-item]
        return {k: v for k, v in groups.items() if v}

    def act(
        self,
        obs: Obs,
        proprio: np.ndarray | None = None,
        *,
        cameras: Sequence[str] | None = None,
        deterministic: bool = False,
    ) -> np.ndarray:
        """One action for one observation {camera: uint8 (C, H, W)} (see `mvd.agents.policy`)."""
        return act_with(
            self.rep,
            self.state.encoders,
            self.state.actor,
            self.spec,
            obs,
            proprio,
            cameras=cameras,
            deterministic=deterministic,
            generator=self.state.act_generator,
            device=self.device,
        )

    def policy_tensors(self) -> dict[str, Tensor]:
        """Encoders + actor weights, float32 CPU copies: what the learner broadcasts."""
        return policy_tensors(self.state.encoders, self.state.actor)

    def state_dict(self) -> dict[str, Any]:
        return self.state.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.state.load_state_dict(state)

    # -- the update's parts ----------------------------------------------------------------------
    def _autocast(self) -> AbstractContextManager[object]:
        if self.precision == "bfloat16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return nullcontext()

    def _stack(self, images: dict[str, Tensor], name: str) -> Tensor:
        missing = [c for c in self.spec.cameras if c not in images]
        if missing:
            raise ValueError(f"batch.{name} lacks camera(s) {missing}")
        x = torch.stack([images[c] for c in self.spec.cameras], dim=1).to(self.device)
        B = x.shape[0]
        if x.dtype != torch.uint8 or tuple(x.shape[2:]) != self.spec.image_shape:
            raise ValueError(
                f"batch.{name} must be uint8 (B, {self.spec.image_shape}) per camera, got "
                f"{x.dtype} {tuple(x.shape[:1]) + tuple(x.shape[2:])}"
            )
        return x.view(B, len(self.spec.cameras), *self.spec.image_shape)

    def _with_proprio(self, z_VBZ: Tensor, proprio_BP: Tensor | None, views: int) -> Tensor:
        if not self.spec.proprio_dim:
            return z_VBZ
        if proprio_BP is None:
            raise ValueError(f"batch needs proprio ({self.spec.proprio_dim},) for this spec")
        return torch.cat([z_VBZ, proprio_BP.to(self.device).float().repeat(views, 1)], dim=-1)

    def _forward(self, batch: Batch, *, step: int, force_all: bool = False) -> _Forward:
        st, cfg, rep, base, aux = self.state, self.cfg, self.rep, self.base, self.aux
        gen, dev = st.update_generator, self.device
        obs_BN = self._stack(batch.obs, "obs")
        next_BN = self._stack(batch.next_obs, "next_obs")
        B, M, K = obs_BN.shape[0], base.obs_views, base.next_views
        action = batch.action.to(dev).float()
        reward = batch.reward.to(dev).float().view(B, 1)
        not_done = batch.not_done.to(dev).float().view(B, 1)
        do_aux = aux.enabled and (force_all or aux.active(step))
        do_actor_obs = force_all or step % cfg.actor_update_every == 0
        do_recon = st.decoder is not None and (force_all or step % cfg.decoder_update_every == 0)
        alpha = st.log_alpha.detach().exp()

        # 1. Augment; cameras per sample, shared by every view and loss of this update.
        obs_V, next_V = base.augment(obs_BN, next_BN, gen)
        pick = rep.draw(B, gen, dev)

        # 2. Encode each camera once.
        enc = self._encode(obs_BN, obs_V, next_V, B, do_aux=do_aux, do_actor_obs=do_actor_obs)

        # 3. Critic: y = r + γ (min Q̄(z̄', a') - α log π(a'|z')), a' ~ π(z'), mean over K views.
        with torch.no_grad():
            z_next = self._with_proprio(  # the actor's z' (a' ~ π(z'))
                rep.compose_actor(st.encoders, enc.next_online, pick.repeat(K)),
                batch.next_proprio,
                K,
            )
            z_next_target = self._with_proprio(
                rep.compose(st.target_encoders, enc.next_target, pick.repeat(K)),
                batch.next_proprio,
                K,
            )
            nxt = st.actor.sample(z_next, gen)
            tq1, tq2 = st.critic_target(z_next_target, nxt.action_BA)
            y_KB1 = critic_target(
                reward.repeat(K, 1),
                not_done.repeat(K, 1),
                tq1,
                tq2,
                nxt.log_pi_B1,
                alpha=alpha,
                discount=cfg.discount,
            )
            y_B1 = y_KB1.view(K, B, 1).mean(0)
        z_VB = self._with_proprio(
            rep.compose(st.encoders, enc.obs, pick.repeat(M)), batch.proprio, M
        )
        q1, q2 = st.critic(z_VB, action.repeat(M, 1))
        loss_critic = sum(
            (critic_loss(q1[v * B : (v + 1) * B], q2[v * B : (v + 1) * B], y_B1) for v in range(M)),
            torch.zeros((), device=dev),
        )

        # 4. Auxiliary loss on the same features (view 0).
        aux_out = None
        if do_aux:
            aux_out = aux.loss(
                AuxInputs(
                    feats=enc.obs.view(slice(0, B)),
                    next_private_BND=enc.next_private_grad,
                    keys=enc.keys,
                    next_private_keys_BND=enc.next_private_keys,
                ),
                st.aux,
                gen,
            )

        # 5. Reconstruction (SAC-AE): camera n from the representation's decoder input.
        recon = None
        if do_recon:
            assert st.decoder is not None
            dec_in = rep.decoder_inputs(enc.obs.view(slice(0, B)), pick)
            recon = base.reconstruction(st.decoder, dec_in, obs_BN, gen, self._autocast)

        # The actor's input: the critic's z detached (the actor loss never reaches the
        # encoders), or the actor's own head on detached convs.
        if enc.actor_obs is not None:
            z_critic = rep.compose(st.encoders, enc.actor_obs, pick).detach()
            z_critic = self._with_proprio(z_critic, batch.proprio, 1)
        else:
            z_critic = z_VB[:B].detach()
        z_actor = z_critic
        if rep.own_actor_head:
            seen = enc.actor_obs if enc.actor_obs is not None else enc.obs.view(slice(0, B))
            z_actor = self._with_proprio(
                rep.compose_actor(st.encoders, seen, pick), batch.proprio, 1
            )
        return _Forward(
            critic_loss=loss_critic,
            q1=q1.detach().mean(),
            q2=q2.detach().mean(),
            target_q=y_B1.mean(),
            aux=aux_out,
            recon=recon,
            z_actor_BZ=z_actor,
            z_critic_BZ=z_critic,
        )

    def _encode(
        self,
        obs_BN: Tensor,
        obs_V: Tensor,
        next_V: Tensor,
        B: int,
        *,
        do_aux: bool,
        do_actor_obs: bool,
    ) -> _Encoded:
        st, rep, aux, gen = self.state, self.rep, self.aux, self.state.update_generator
        K = self.base.next_views
        need_next_p = do_aux and aux.needs_next_private and rep.has_private
        with self._autocast():
            # The pixels in the convs' dtype and layout once, for every encoder below (each
            # would otherwise convert the same batch again: ~1 % of a Panda MVD update).
            cl = self.cfg.channels_last
            unaugmented = obs_BN is obs_V
            obs_V = conv_input(obs_V, channels_last=cl)
            next_V = conv_input(next_V, channels_last=cl)
            if unaugmented:
                obs_BN = obs_V
            # With gradient: o_t for critic, aux and decoder. VIB samples its bottleneck in every
            # pass here (`noise`), as Hsu et al.'s update; the other methods draw nothing.
            obs = rep.encode(st.encoders, obs_V, noise=gen)
            next_private_grad = None
            if need_next_p:  # L^P's positive p_{t+1} = g_φ(o_{t+1}), with gradient (view 0)
                next_private_grad = rep.encode(st.encoders, next_V[:B], shared=False).private_BND
            with torch.no_grad():
                if next_private_grad is None:
                    next_online = rep.encode(st.encoders, next_V, noise=gen)
                else:  # reuse the view-0 private part computed above
                    nxt = rep.encode(st.encoders, next_V, private=False, noise=gen)
                    rest = [next_private_grad.detach()]
                    if K > 1:
                        later = rep.encode(st.encoders, next_V[B:], shared=False).private_BND
                        assert later is not None
                        rest.append(later)
                    next_online = Features(nxt.shared_BND, torch.cat(rest))
                next_target = rep.encode(st.target_encoders, next_V, noise=gen, actor=False)
                actor_obs = None
                if do_actor_obs and self.base.actor_on_unaugmented:
                    actor_obs = rep.encode(st.encoders, obs_BN, noise=gen)
                keys, next_private_keys = None, None
                if do_aux and aux.needs_keys:
                    key_nets = (
                        st.key_encoders if st.key_encoders is not None else st.target_encoders
                    )
                    keys = rep.encode(key_nets, obs_V[:B], actor=False)
                    if st.key_encoders is None:
                        next_private_keys = next_target.view(slice(0, B)).private_BND
                    else:
                        next_private_keys = rep.encode(
                            key_nets, next_V[:B], shared=False
                        ).private_BND
        return _Encoded(
            obs, next_online, next_target, next_private_grad, actor_obs, keys, next_private_keys
        )

    def _actor_and_alpha_step(
        self, z_actor_BZ: Tensor, z_critic_BZ: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        st = self.state
        opt = st.optimizers
        out = st.actor.sample(z_actor_BZ, st.update_generator)
        q1, q2 = st.critic(z_critic_BZ, out.action_BA)  # the critic after this update's step
        a_loss = actor_loss(out.log_pi_B1, q1, q2, alpha=st.log_alpha.detach().exp())
        opt["actor"].zero_grad(set_to_none=True)
        mine = _params(st.actor, *self.rep.actor_modules(st.encoders))
        a_loss.backward(inputs=mine)  # no gradient into the critic or the critic's encoders
        opt["actor"].step()
        al_loss = alpha_loss(st.log_alpha, out.log_pi_B1, target_entropy=self.target_entropy)
        opt["alpha"].zero_grad(set_to_none=True)
        al_loss.backward()
        opt["alpha"].step()
        return a_loss.detach(), al_loss.detach(), -out.log_pi_B1.detach().mean()

    def _update_targets(self) -> None:
        st, cfg = self.state, self.cfg
        _polyak(st.critic_target, st.critic, cfg.critic_tau)
        _polyak(st.target_encoders, st.encoders, cfg.encoder_tau)
        if st.key_encoders is not None:
            _polyak(st.key_encoders, st.encoders, cfg.mvd.key_tau)


@dataclass(frozen=True)
class _Encoded:
    obs: Features
    next_online: Features
    next_target: Features
    next_private_grad: Tensor | None
    actor_obs: Features | None
    keys: Features | None
    next_private_keys: Tensor | None


def _or_nan(t: Tensor | None, nan: Tensor) -> Tensor:
    return nan if t is None else t.detach()


__all__ = ["Agent", "LossTerms", "UpdateStats", "make_base"]
