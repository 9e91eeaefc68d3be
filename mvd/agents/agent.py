"""The learner's algorithm object: `update(batch) -> UpdateStats`, `act`, state, broadcast weights.

`Agent.update` reads in the paper's order (DrQ-v2's shape): 1. `_inputs` (augment, cameras),
2. `_encode` (each camera once), 3. `_critic_loss`, 4. `_aux_loss`, 5. `_recon_loss`, the
optimisers of 3-5 in `_encoder_steps`, 6. `_actor_and_alpha_step`, 7. `_update_targets`.
Which Adam steps which loss, and where this departs from the official code: docs/update.md.
"""

# Shape-suffixed field names (z_shared_BND: batch B, cameras N, features D):
# ruff: noqa: N815

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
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
class _Inputs:
    """Step 1's batch on the device: the cameras stacked, the augmented views, the cameras
    (i, j) drawn per sample."""

    obs_BN: Tensor
    obs_V: Tensor
    """M augmented views of o_t, stacked on the batch axis (SAC-AE: o_t itself)."""
    next_V: Tensor
    """K augmented views of o_{t+1}."""
    pick: Any
    """The per-sample cameras (`Representation.draw`), shared by every view and loss."""
    action: Tensor
    reward_B1: Tensor
    not_done_B1: Tensor
    proprio: Tensor | None
    next_proprio: Tensor | None
    B: int
    M: int
    K: int


@dataclass(frozen=True)
class _Critic:
    loss: Tensor
    q1: Tensor
    q2: Tensor
    target_q: Tensor
    z_VB: Tensor
    """The critic's input (z ++ proprio) of every view of o_t, with gradient."""


@dataclass(frozen=True)
class _ActorStep:
    actor_loss: Tensor
    alpha_loss: Tensor
    entropy: Tensor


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
        """One gradient update on `batch`, in the paper's order (the module docstring)."""
        st, cfg = self.state, self.cfg
        step = st.step
        do_actor = step % cfg.actor_update_every == 0
        x = self._inputs(batch)  # 1.
        enc = self._encode(x, with_aux=self._aux_due(step), with_actor_obs=do_actor)  # 2.
        critic = self._critic_loss(x, enc)  # 3.
        aux = self._aux_loss(x, enc) if self._aux_due(step) else None  # 4.
        recon = self._recon_loss(x, enc) if self._recon_due(step) else None  # 5.
        z_actor, z_critic = self._actor_inputs(x, enc, critic)  # at θ_t, as every loss above
        aux_step = self._encoder_steps(critic.loss, aux, recon)
        actor = self._actor_and_alpha_step(z_actor, z_critic) if do_actor else None  # 6.
        if step % cfg.target_update_every == 0:
            self._update_targets()  # 7.
        if aux_step is not None:
            aux_step()
        st.step += 1
        return self._stats(critic, aux, recon, actor)

    def loss_terms(self, batch: Batch) -> LossTerms:
        """All losses of an update on `batch` with their graphs, nothing stepped (for tests).

        Consumes the update generator like an update does.
        """
        st = self.state
        x = self._inputs(batch)
        enc = self._encode(x, with_aux=self.aux.enabled, with_actor_obs=True)
        critic = self._critic_loss(x, enc)
        aux = self._aux_loss(x, enc) if self.aux.enabled else None
        recon = self._recon_loss(x, enc) if st.decoder is not None else None
        z_actor, z_critic = self._actor_inputs(x, enc, critic)
        out = st.actor.sample(z_actor, st.update_generator)
        q1, q2 = st.critic(z_critic, out.action_BA)
        alpha = st.log_alpha.exp()
        return LossTerms(
            critic=critic.loss,
            actor=actor_loss(out.log_pi_B1, q1, q2, alpha=alpha),
            alpha=alpha_loss(st.log_alpha, out.log_pi_B1, target_entropy=self.target_entropy),
            aux=aux,
            recon=recon,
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

    def _aux_due(self, step: int) -> bool:
        return self.aux.enabled and self.aux.active(step)

    def _recon_due(self, step: int) -> bool:
        return self.state.decoder is not None and step % self.cfg.decoder_update_every == 0

    def _inputs(self, batch: Batch) -> _Inputs:
        """1. The batch on the device, augmented (DrQ: random shifts; SAC-AE: none), and the
        cameras (i, j) per sample."""
        dev, gen = self.device, self.state.update_generator
        obs_BN = self._stack(batch.obs, "obs")
        next_BN = self._stack(batch.next_obs, "next_obs")
        B = obs_BN.shape[0]
        obs_V, next_V = self.base.augment(obs_BN, next_BN, gen)
        return _Inputs(
            obs_BN=obs_BN,
            obs_V=obs_V,
            next_V=next_V,
            pick=self.rep.draw(B, gen, dev),
            action=batch.action.to(dev).float(),
            reward_B1=batch.reward.to(dev).float().view(B, 1),
            not_done_B1=batch.not_done.to(dev).float().view(B, 1),
            proprio=batch.proprio,
            next_proprio=batch.next_proprio,
            B=B,
            M=self.base.obs_views,
            K=self.base.next_views,
        )

    def _critic_loss(self, x: _Inputs, enc: _Encoded) -> _Critic:
        """3. L_Q (eq. 7): y = r + γ (min Q̄(z̄', a') - α log π(a'|z')), a' ~ π(z'), averaged
        over the K views of o_{t+1}; the loss summed over the M views of o_t."""
        st, rep, B, M, K = self.state, self.rep, x.B, x.M, x.K
        with torch.no_grad():
            z_next = self._with_proprio(  # the actor's z' (a' ~ π(z'))
                rep.compose_actor(st.encoders, enc.next_online, x.pick.repeat(K)),
                x.next_proprio,
                K,
            )
            z_next_target = self._with_proprio(
                rep.compose(st.target_encoders, enc.next_target, x.pick.repeat(K)),
                x.next_proprio,
                K,
            )
            nxt = st.actor.sample(z_next, st.update_generator)
            tq1, tq2 = st.critic_target(z_next_target, nxt.action_BA)
            y_KB1 = critic_target(
                x.reward_B1.repeat(K, 1),
                x.not_done_B1.repeat(K, 1),
                tq1,
                tq2,
                nxt.log_pi_B1,
                alpha=st.log_alpha.detach().exp(),
                discount=self.cfg.discount,
            )
            y_B1 = y_KB1.view(K, B, 1).mean(0)
        z_VB = self._with_proprio(rep.compose(st.encoders, enc.obs, x.pick.repeat(M)), x.proprio, M)
        q1, q2 = st.critic(z_VB, x.action.repeat(M, 1))
        loss = sum(
            (critic_loss(q1[v * B : (v + 1) * B], q2[v * B : (v + 1) * B], y_B1) for v in range(M)),
            torch.zeros((), device=self.device),
        )
        return _Critic(loss, q1.detach().mean(), q2.detach().mean(), y_B1.mean(), z_VB)

    def _aux_loss(self, x: _Inputs, enc: _Encoded) -> AuxOutput:
        """4. The auxiliary loss (L^MVD, eqs. 3-5; VIB's β·KL) on view 0's features."""
        inputs = AuxInputs(
            feats=enc.obs.view(slice(0, x.B)),
            next_private_BND=enc.next_private_grad,
            keys=enc.keys,
            next_private_keys_BND=enc.next_private_keys,
        )
        return self.aux.loss(inputs, self.state.aux, self.state.update_generator)

    def _recon_loss(self, x: _Inputs, enc: _Encoded) -> ReconLoss:
        """5. L_rec (SAC-AE): a camera's image from the representation's decoder input."""
        st = self.state
        assert st.decoder is not None
        dec_in = self.rep.decoder_inputs(enc.obs.view(slice(0, x.B)), x.pick)
        return self.base.reconstruction(
            st.decoder, dec_in, x.obs_BN, st.update_generator, self._autocast
        )

    def _encoder_steps(
        self, critic: Tensor, aux: AuxOutput | None, recon: ReconLoss | None
    ) -> Callable[[], None] | None:
        """The Adams of steps 3-5, every gradient taken at θ_t from the one encoding before any
        step: "critic" steps L_Q (+ L^MVD or β·KL, eq. 6); "encoder" and "decoder" step L_rec.
        The reference variant's "aux" Adam steps L^MVD after the targets (the official code's
        order): returned, to be called then."""
        st, opt = self.state, self.state.optimizers
        enc_params = _without(_params(st.encoders), *self.rep.actor_modules(st.encoders))
        rec_params = enc_params + _params(st.decoder)
        aux_params = enc_params + _params(st.aux)
        rec_grads = None
        if recon is not None:
            rec_grads = torch.autograd.grad(
                recon.total, rec_params, retain_graph=True, allow_unused=True
            )
        aux_grads = None
        loss = critic
        if aux is not None and self.aux.separate_optimizer:
            aux_grads = torch.autograd.grad(
                aux.loss, aux_params, retain_graph=True, allow_unused=True
            )
        elif aux is not None:
            loss = loss + aux.loss
        opt["critic"].zero_grad(set_to_none=True)
        loss.backward()
        opt["critic"].step()
        if rec_grads is not None:
            _step_with(opt["encoder"], rec_params, rec_grads, "encoder")
            _step_with(opt["decoder"], rec_params, rec_grads, "decoder")
        if aux_grads is None:
            return None
        grads = aux_grads
        return lambda: _step_with(opt["aux"], aux_params, grads, "aux")

    def _actor_inputs(self, x: _Inputs, enc: _Encoded, critic: _Critic) -> tuple[Tensor, Tensor]:
        """(the actor's z, the critic's z) of view 0, both without gradient into the critic's
        encoders: the critic's z detached, or the actor's own head on detached convs."""
        st, rep, B = self.state, self.rep, x.B
        if enc.actor_obs is not None:
            z_critic = rep.compose(st.encoders, enc.actor_obs, x.pick).detach()
            z_critic = self._with_proprio(z_critic, x.proprio, 1)
        else:
            z_critic = critic.z_VB[:B].detach()
        z_actor = z_critic
        if rep.own_actor_head:
            seen = enc.actor_obs if enc.actor_obs is not None else enc.obs.view(slice(0, B))
            z_actor = self._with_proprio(rep.compose_actor(st.encoders, seen, x.pick), x.proprio, 1)
        return z_actor, z_critic

    def _stats(
        self,
        critic: _Critic,
        aux: AuxOutput | None,
        recon: ReconLoss | None,
        actor: _ActorStep | None,
    ) -> UpdateStats:
        nan = torch.full((), _NAN, device=self.device)
        return UpdateStats(
            critic_loss=critic.loss.detach(),
            actor_loss=nan if actor is None else actor.actor_loss,
            alpha_loss=nan if actor is None else actor.alpha_loss,
            alpha=self.state.log_alpha.detach().exp(),
            entropy=nan if actor is None else actor.entropy,
            q1=critic.q1,
            q2=critic.q2,
            target_q=critic.target_q,
            aux_loss=nan if aux is None else aux.loss.detach(),
            mvd_shared=_or_nan(None if aux is None else aux.mvd_shared, nan),
            mvd_private=_or_nan(None if aux is None else aux.mvd_private, nan),
            recon_loss=nan if recon is None else recon.mse.detach(),
            vib_kl=_or_nan(None if aux is None else aux.vib_kl, nan),
        )

    def _encode(self, x: _Inputs, *, with_aux: bool, with_actor_obs: bool) -> _Encoded:
        """2. Each camera encoded once: online encoders on o_t (with gradient), online and
        target encoders on o_{t+1} (no gradient), and what the auxiliary loss needs (the online
        p_{t+1} with gradient for L^P, EMA keys for the reference variant)."""
        st, rep, gen = self.state, self.rep, self.state.update_generator
        obs_BN, obs_V, next_V, B, K = x.obs_BN, x.obs_V, x.next_V, x.B, x.K
        do_aux, do_actor_obs = with_aux, with_actor_obs
        need_next_p = do_aux and self.aux.needs_next_private and rep.has_private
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
                if do_aux and self.aux.needs_keys:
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

    def _actor_and_alpha_step(self, z_actor_BZ: Tensor, z_critic_BZ: Tensor) -> _ActorStep:
        """6. The "actor" Adam steps L_π (eq. 8) against the just-stepped critic (the online
        Q, as the official code, where the paper writes Q̄), then the "alpha" Adam α's loss."""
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
        return _ActorStep(a_loss.detach(), al_loss.detach(), -out.log_pi_B1.detach().mean())

    def _update_targets(self) -> None:
        """7. Polyak of the target critic (τ_Q), the target encoders (τ_enc), the EMA keys."""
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
