"""`Agent.update` written to be read (CleanRL's style): every loss encodes the batch again
through the encoders it needs, as the official MVD code does, and one plain Adam per loss of
SAC-AE's structure steps it. tests/test_update_fidelity.py checks that it moves every
parameter as `Agent.update` does; benchmarks/bench_learner.py times it as the official code's
cost (its re-encoding, NCHW fp32). Not used in training. The order: docs/update.md."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mvd.agents.agent import Agent
from mvd.agents.aux import AuxInputs
from mvd.losses import actor_loss, alpha_loss, critic_loss, critic_target
from mvd.types import Batch

Optimizers = dict[str, torch.optim.Optimizer]


def params(*modules: nn.Module | None) -> list[nn.Parameter]:
    return [p for m in modules if m is not None for p in m.parameters()]


def reference_optimizers(agent: Agent) -> Optimizers:
    """Plain Adams over the modules each loss trains (SAC-AE's and the official code's):
    critic (critic + encoders [+ W, paper variant]) <- L_Q + L^MVD; encoder (encoders) and
    decoder (decoder, weight decay) <- L_rec; aux (encoders + W; reference variant) <- L^MVD;
    actor (actor [+ its own encoder head]) <- L_π; alpha <- α's loss."""
    st, cfg = agent.state, agent.cfg
    heads = agent.rep.actor_modules(st.encoders)
    head_ids = {id(p) for p in params(*heads)}
    encoders = [p for p in params(st.encoders) if id(p) not in head_ids]
    separate_aux = agent.aux.separate_optimizer

    def adam(ps: list[nn.Parameter], **kw: object) -> torch.optim.Adam:
        return torch.optim.Adam(ps, foreach=False, fused=False, **kw)  # type: ignore[arg-type]

    opts: Optimizers = {
        "critic": adam(
            params(st.critic) + encoders + ([] if separate_aux else params(st.aux)), lr=cfg.lr
        ),
        "actor": adam(params(st.actor, *heads), lr=cfg.lr),
        "alpha": adam([st.log_alpha], lr=cfg.alpha_lr, betas=cfg.alpha_betas),  # type: ignore[list-item]
    }
    if st.decoder is not None:
        opts["encoder"] = adam(encoders, lr=cfg.lr)
        opts["decoder"] = adam(params(st.decoder), lr=cfg.lr, weight_decay=cfg.decoder_weight_decay)
    if separate_aux:
        opts["aux"] = adam(encoders + params(st.aux), lr=cfg.lr, betas=(0.9, 0.999))
    return opts


def _step(opt: torch.optim.Optimizer, loss: Tensor) -> list[tuple[Tensor, Tensor | None]]:
    """The gradient of `loss` for `opt`'s parameters, taken now (at θ_t), to step later."""
    ps = [p for g in opt.param_groups for p in g["params"]]
    grads = torch.autograd.grad(loss, ps, retain_graph=True, allow_unused=True)
    return list(zip(ps, grads, strict=True))


def _apply(opt: torch.optim.Optimizer, grads: list[tuple[Tensor, Tensor | None]]) -> None:
    for p, g in grads:
        p.grad = g
    opt.step()
    opt.zero_grad(set_to_none=True)


def reference_update(agent: Agent, batch: Batch, opts: Optimizers) -> None:
    """One update of `agent` on `batch` with `opts` (`reference_optimizers`)."""
    st, cfg, rep, base, aux = agent.state, agent.cfg, agent.rep, agent.base, agent.aux
    gen, dev, step = st.update_generator, agent.device, st.step

    # 1. augment; the cameras (i, j) per sample, one draw for every loss (as Agent.update)
    obs = torch.stack([batch.obs[c] for c in agent.spec.cameras], 1).to(dev)
    nxt = torch.stack([batch.next_obs[c] for c in agent.spec.cameras], 1).to(dev)
    B, M, K = obs.shape[0], base.obs_views, base.next_views
    obs_V, next_V = base.augment(obs, nxt, gen)
    pick = rep.draw(B, gen, dev)
    action = batch.action.to(dev).float()
    reward = batch.reward.to(dev).float().view(B, 1)
    not_done = batch.not_done.to(dev).float().view(B, 1)
    alpha = st.log_alpha.detach().exp()

    def z(nets: nn.ModuleDict, x: Tensor, proprio: Tensor | None, *, actor: bool = False) -> Tensor:
        """Encode images `x` (V*B samples) again and compose z (++ proprio) of the picks."""
        views = x.shape[0] // B
        feats = rep.encode(nets, x)
        compose = rep.compose_actor if actor else rep.compose
        out = compose(nets, feats, pick.repeat(views))
        if not agent.spec.proprio_dim:
            return out
        assert proprio is not None
        return torch.cat([out, proprio.to(dev).float().repeat(views, 1)], -1)

    # 3. L_Q (eq. 7): y from the target critic on the target encoders, a' ~ π(z')
    with torch.no_grad():
        a_next = st.actor.sample(z(st.encoders, next_V, batch.next_proprio, actor=True), gen)
        tq1, tq2 = st.critic_target(
            z(st.target_encoders, next_V, batch.next_proprio), a_next.action_BA
        )
        y = critic_target(
            reward.repeat(K, 1),
            not_done.repeat(K, 1),
            tq1,
            tq2,
            a_next.log_pi_B1,
            alpha=alpha,
            discount=cfg.discount,
        )
        y = y.view(K, B, 1).mean(0)
    z_obs = z(st.encoders, obs_V, batch.proprio)
    q1, q2 = st.critic(z_obs, action.repeat(M, 1))
    l_q = sum(critic_loss(q1[v * B : (v + 1) * B], q2[v * B : (v + 1) * B], y) for v in range(M))
    assert isinstance(l_q, Tensor)

    # 4. L^MVD (eqs. 3-5), or VIB's β·KL, on view 0 encoded again
    l_aux = None
    if aux.enabled and aux.active(step):
        feats = rep.encode(st.encoders, obs_V[:B])
        next_p = keys = next_keys = None
        if aux.needs_next_private and rep.has_private:
            next_p = rep.encode(st.encoders, next_V[:B], shared=False).private_BND
        if aux.needs_keys:
            key_nets = st.key_encoders if st.key_encoders is not None else st.target_encoders
            with torch.no_grad():
                keys = rep.encode(key_nets, obs_V[:B], actor=False)
                next_keys = rep.encode(key_nets, next_V[:B], shared=False).private_BND
        l_aux = aux.loss(AuxInputs(feats, next_p, keys, next_keys), st.aux, gen).loss

    # 5. L_rec (SAC-AE) from view 0 encoded again
    l_rec = None
    if st.decoder is not None and step % cfg.decoder_update_every == 0:
        dec_in = rep.decoder_inputs(rep.encode(st.encoders, obs_V[:B]), pick)
        l_rec = base.reconstruction(st.decoder, dec_in, obs, gen, agent._autocast).total

    # every gradient at θ_t, then the steps
    separate_aux = l_aux is not None and "aux" in opts
    g_critic = _step(opts["critic"], l_q if l_aux is None or separate_aux else l_q + l_aux)
    g_rec = (
        None if l_rec is None else (_step(opts["encoder"], l_rec), _step(opts["decoder"], l_rec))
    )
    g_aux = _step(opts["aux"], l_aux) if separate_aux and l_aux is not None else None
    x_actor = obs if base.actor_on_unaugmented else obs_V[:B]
    with torch.no_grad():
        z_critic = z(st.encoders, x_actor, batch.proprio)
    z_actor = z(st.encoders, x_actor, batch.proprio, actor=True) if rep.own_actor_head else z_critic
    _apply(opts["critic"], g_critic)
    if g_rec is not None:
        _apply(opts["encoder"], g_rec[0])
        _apply(opts["decoder"], g_rec[1])

    # 6. L_π (eq. 8) against the stepped critic, then α
    if step % cfg.actor_update_every == 0:
        out = st.actor.sample(z_actor if rep.own_actor_head else z_actor.detach(), gen)
        q1, q2 = st.critic(z_critic, out.action_BA)
        l_pi = actor_loss(out.log_pi_B1, q1, q2, alpha=alpha)
        _apply(opts["actor"], _step(opts["actor"], l_pi))
        l_alpha = alpha_loss(st.log_alpha, out.log_pi_B1, target_entropy=agent.target_entropy)
        _apply(opts["alpha"], _step(opts["alpha"], l_alpha))

    # 7. Polyak averages
    if step % cfg.target_update_every == 0:
        with torch.no_grad():
            pairs = [
                (st.critic_target, st.critic, cfg.critic_tau),
                (st.target_encoders, st.encoders, cfg.encoder_tau),
            ]
            if st.key_encoders is not None:
                pairs.append((st.key_encoders, st.encoders, cfg.mvd.key_tau))
            for target, online, tau in pairs:
                for t, o in zip(target.parameters(), online.parameters(), strict=True):
                    t.lerp_(o, tau)
    if g_aux is not None:
        _apply(opts["aux"], g_aux)  # the reference variant: after the targets
    st.step += 1


__all__ = ["params", "reference_optimizers", "reference_update"]
