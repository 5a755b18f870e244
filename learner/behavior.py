"""Actor-critic trained in imagination, and Plan2Explore's ensemble.

Imagined trajectories: states s_0..s_H [H+1, N, ...] from N start states (every valid
posterior of the batch); action[t] is taken in s_t; reward[t] and cont[t] belong to arriving
at s_t. cont[0], the start's own discount * (1 - is_terminal), enters the loss weights; how
the returns index reward and cont is `behavior.returns` (maths.imagined_targets).
"""

import copy
from collections.abc import Callable

import torch
from torch import nn

from learner.maths import disagreement, imagined_targets, percentile_scale, unimix
from learner.nets import OneHotFeat, mlp
from learner.world_model import ScalarHead, WorldModel


def choose(logits: torch.Tensor, sample: bool = True) -> torch.Tensor:
    """One-hot actions [N, A] from logits [N, A]: sampled, or the mode."""
    if sample:
        # torch.multinomial(probs, 1)'s own draw, argmax probs / q with q ~ Exp(1) (the same
        # bits and draws), without its dozen small ops checking the probabilities.
        probs = logits.softmax(-1)
        index = (probs / torch.empty_like(probs).exponential_()).argmax(-1, keepdim=True)
    else:
        index = logits.argmax(-1, keepdim=True)
    return torch.zeros_like(logits, dtype=torch.float32).scatter_(-1, index, 1.0)


class ActorCritic(nn.Module):
    def __init__(self, feat_dim: int, action_dim: int, config):
        super().__init__()
        model, self.cfg = config.model, config.behavior
        self.mix, self.action_dim = model.unimix, action_dim
        self.actor = mlp(feat_dim, action_dim, model.units, model.layers, model.norm, model.act)
        self.critic = ScalarHead(feat_dim, model, self.cfg.critic_head)
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.register_buffer("return_range", torch.zeros(2))
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))

    def logits(self, feat: torch.Tensor) -> torch.Tensor:
        return unimix(self.actor(feat), self.mix)

    def act(self, feat: torch.Tensor, sample: bool = True) -> torch.Tensor:
        return choose(self.logits(feat), sample)

    def loss(self, world_model: WorldModel, start: dict[str, torch.Tensor],
             start_cont: torch.Tensor, reward_fn: Callable) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """(actor loss, critic loss, metrics) from imagining H steps from start [N, ...].

        start_cont [N]: 1 - is_terminal of the start states. reward_fn(feat [H+1, N, F] (a
        OneHotFeat), actions [H+1, N, A]) -> [H+1, N]. The world model is not updated here: imagination
        runs without gradients (REINFORCE needs none through the dynamics).
        """
        cfg = self.cfg
        logits = []  # the actor's at each imagined decision, kept with their gradients

        def policy(feat):
            with torch.enable_grad():
                logits.append(self.logits(feat))
            return choose(logits[-1].detach())

        with torch.no_grad():
            states, actions = world_model.rssm.imagine(policy, start, cfg.horizon)
            feat = world_model.rssm.onehot_feat(states)
            reward = reward_fn(feat, actions)
            cont = cfg.discount * world_model.cont(feat)
            cont[0] = cfg.discount * start_cont
        critic_out = self.critic.net(feat)  # [H+1, N, 1 or K]: the values and the loss's
        with torch.no_grad():
            slow = cfg.critic_target == "slow"
            value = self.slow_critic(feat) if slow else self.critic.mean(critic_out.detach())
            returns, target, weight = imagined_targets(reward, cont, value, cfg.lam, cfg.discount,
                                                       cfg.returns)
            steps = target.shape[0]  # the actor's steps: H (returns=next) or H - 1 (arrival)
            advantage = target - value[:steps]
            if cfg.return_norm:
                scale, new_range = percentile_scale(returns, self.return_range)
                self.return_range.copy_(new_range)
                advantage = advantage / scale
            if cfg.slowreg:
                slow_value = value[:-1] if slow else self.slow_critic(feat[:-1])
        logp_all = torch.stack(logits[:steps]).log_softmax(-1)
        logp = (logp_all * actions[:steps]).sum(-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        actor_loss = -(weight[:steps] * (logp * advantage + cfg.entropy * entropy)).mean()
        critic_loss = self.critic.nll(critic_out[:-1], returns)
        if cfg.slowreg:
            critic_loss = critic_loss + cfg.slowreg * self.critic.nll(critic_out[:-1], slow_value)
        critic_loss = (weight[:-1] * critic_loss).mean()
        metrics = {"imagined_return": returns[0].mean(), "imagined_reward": reward[1:].mean(),
                   "actor_entropy": entropy.mean(), "advantage": advantage.mean()}
        return actor_loss, critic_loss, metrics

    def update_slow_critic(self) -> None:
        """Every `slow_critic_every` updates: a hard copy (mix 1) or an EMA step."""
        self.updates += 1
        if int(self.updates) % self.cfg.slow_critic_every == 0:
            mix = self.cfg.slow_critic_mix
            with torch.no_grad():
                for slow, fast in zip(self.slow_critic.parameters(), self.critic.parameters()):
                    slow.lerp_(fast, mix)


class EnsembleLinear(nn.Module):
    """K independent linear layers in one batched matmul: [K, M, I] -> [K, M, O]; with
    `shared_input` the input is one [M, I] for all members, done as a single [I, K*O] matmul."""

    def __init__(self, members: int, inp: int, out: int, shared_input: bool = False):
        super().__init__()
        bound = inp ** -0.5
        self.weight = nn.Parameter(torch.empty(members, inp, out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(members, 1, out))
        self.shared_input = shared_input

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.shared_input:
            k, inp, out = self.weight.shape
            y = x @ self.weight.permute(1, 0, 2).reshape(inp, k * out)  # [M, K*O]
            return y.reshape(-1, k, out).transpose(0, 1) + self.bias
        return torch.bmm(x, self.weight) + self.bias


class Plan2Explore(nn.Module):
    """An ensemble of one-step predictors of the next stochastic latent from (feat, action);
    their disagreement is the intrinsic reward. Trained on posteriors with the world model
    frozen (its inputs and targets are detached)."""

    def __init__(self, feat_dim: int, action_dim: int, target_dim: int, config):
        super().__init__()
        p2e = config.plan2explore
        k, units = p2e.ensemble, p2e.units
        act = nn.ELU if config.model.act == "elu" else nn.SiLU
        layers = [EnsembleLinear(k, feat_dim + action_dim, units, True), act()]
        for _ in range(p2e.layers - 1):
            layers += [EnsembleLinear(k, units, units), act()]
        self.net = nn.Sequential(*layers, EnsembleLinear(k, units, target_dim))
        self.members = k

    def forward(self, feat: torch.Tensor | OneHotFeat, action: torch.Tensor) -> torch.Tensor:
        """[*, F], [*, A] -> predictions [K, *, target]."""
        x = torch.cat([feat.dense() if isinstance(feat, OneHotFeat) else feat, action], -1)
        lead = x.shape[:-1]
        return self.net(x.reshape(-1, x.shape[-1])).reshape(self.members, *lead, -1)

    def loss(self, post: dict[str, torch.Tensor], action: torch.Tensor, mask: torch.Tensor,
             feat_fn: Callable) -> torch.Tensor:
        """Predicting stoch[t+1] from (feat[t], action[t+1]) on [B, T] posteriors: each
        member's -log N(target; prediction, 1) up to a constant (0.5 x squared error summed
        over dims), averaged over steps and summed over members, as DreamerV2's ensemble.
        mask [B, T] bool marks the steps t+1 that may be predicted (valid, not a reset)."""
        feat = feat_fn(post).detach()
        target = post["stoch"].flatten(-2).detach()
        pred = self(feat[:, :-1], action[:, 1:])
        error = 0.5 * (pred - target[:, 1:]).pow(2).sum(-1)  # [K, B, T-1]
        both = mask[:, 1:].float().unsqueeze(0)
        return (error * both).sum() / both.sum().clamp(min=1)

    def intrinsic(self, feat: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Intrinsic reward [H+1, N] for arriving at each imagined state (0 at the start)."""
        reward = disagreement(self(feat[:-1], actions[:-1]))
        return torch.cat([torch.zeros_like(reward[:1]), reward])
