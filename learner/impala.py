"""IMPALA (Espeholt et al. 2018) and CLEAR (Rolnick et al. 2019): a feed-forward actor-critic
trained with V-trace on unrolls that the workers record, as CORA's monobeast does.

Batch layout [B, T+1] (T = `batch_length` transitions per unroll), the episode layout of
actors/envs.py plus what the behaviour policy computed on each observation: step t holds obs_t,
the one-hot action that led to it, the reward for arriving there, is_first / is_terminal, and
`behaviour_logits` [A] / `behaviour_value` of obs_t. Transition t goes from obs_t by action_t+1
to obs_t+1 with reward_t+1; it exists when both steps are valid (not padding) and obs_t+1 is
not another episode's first. The network sees the previous action and reward beside obs_t.

CLEAR's batches are `batch_size x (1 - replay_fraction)` fresh unrolls from the queue table and
the rest windows of stored episodes from the persistent table (`source` 1); V-trace and the
IMPALA losses cover both, the cloning losses the replayed rows only. Losses are sums over B and
T, as in monobeast. docs/impala.md lists where this differs from CORA and why.
"""

import torch
from torch import nn

from learner.behavior import choose
from learner.config import QUEUE_TABLE, fresh_unrolls
from learner.nets import NatureEncoder, copy_weights, make_encoder, obs_kind
from learner.vtrace import (action_logp, baseline_loss, entropy_loss, policy_cloning_loss,
                            policy_gradient_loss, value_cloning_loss, vtrace)


class ImpalaNet(nn.Module):
    """(obs [*, ...], previous action [*, A], previous reward [*]) -> (logits [*, A], value [*]):
    the Nature CNN for images, the Dreamer learner's grid/vector encoders otherwise, then
    linear policy and value heads on the features, action and reward."""

    def __init__(self, obs_shape: tuple[int, ...], obs_dtype: str, action_dim: int, config):
        super().__init__()
        image = obs_kind(tuple(obs_shape), obs_dtype) == "image"
        self.encoder = NatureEncoder(obs_shape) if image else make_encoder(
            obs_shape, obs_dtype, config.model)
        self.action_dim, self.reward_clip = action_dim, config.impala.reward_clip
        features = self.encoder.out_dim + action_dim + 1
        self.policy_head = nn.Linear(features, action_dim)
        self.value_head = nn.Linear(features, 1)

    def forward(self, obs, prev_action, prev_reward) -> tuple[torch.Tensor, torch.Tensor]:
        if self.reward_clip:
            prev_reward = prev_reward.clamp(-1, 1)
        x = torch.cat([self.encoder(obs), prev_action.float(), prev_reward.float()[..., None]], -1)
        return self.policy_head(x), self.value_head(x).squeeze(-1)


class ImpalaPolicy(nn.Module):
    """act(state, steps) -> (state, action, extras); state = the previous one-hot action [N, A].
    Acts from the first step with its own weights (IMPALA needs no random prefill: V-trace
    corrects for whatever acted), and returns what it computed as the step's behaviour."""

    prefill_at_random = False

    def __init__(self, net: ImpalaNet):
        super().__init__()
        self.net, self.action_dim = net, net.action_dim

    def initial(self, batch: int) -> torch.Tensor:
        return torch.zeros(batch, self.action_dim)

    @torch.inference_mode()
    def act(self, state: torch.Tensor, steps: dict[str, torch.Tensor], evaluate: bool = False):
        """steps: obs [N, ...], is_first [N], reward [N] -> (state, one-hot action [N, A], extras
        {behaviour_logits [N, A], behaviour_value [N]}); `evaluate` takes the most likely action."""
        keep = (~steps["is_first"].bool()).float()
        logits, value = self.net(steps["obs"], state * keep[:, None], steps["reward"] * keep)
        action = choose(logits, sample=not evaluate)
        return action, action, {"behaviour_logits": logits.numpy(), "behaviour_value": value.numpy()}

    def load_acting_weights(self, state: dict[str, torch.Tensor]) -> None:
        copy_weights(self, state)


class ImpalaAgent(nn.Module):
    """The learner's side: `update(batch)`, `policy()`, `sources()`, RMSprop as monobeast."""

    def __init__(self, obs_shape: tuple[int, ...], obs_dtype: str, action_dim: int, config):
        super().__init__()
        self.config, cfg = config, config.impala
        self.net = ImpalaNet(obs_shape, obs_dtype, action_dim, config)
        self.optimizers = {"impala": torch.optim.RMSprop(
            self.net.parameters(), lr=cfg.lr, alpha=cfg.rms_alpha, eps=cfg.rms_eps)}
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        self.anchor = None  # the L2 baseline is the Dreamer learner's (config refuses it here)

    def policy(self) -> ImpalaPolicy:
        return ImpalaPolicy(self.net)

    def sources(self) -> list[tuple[str, int, int]]:
        """(table, rows, sequence length) of each part of a batch: fresh unrolls from the
        queue, then (CLEAR) windows of the persistent table's episodes."""
        config, fresh = self.config, fresh_unrolls(self.config)
        parts = [(QUEUE_TABLE, fresh, config.batch_length + 1)]
        replayed = config.batch_size - fresh
        return parts + ([("", replayed, config.batch_length + 1)] if replayed else [])

    def num_parameters(self) -> dict[str, int]:
        return {"actor_critic": sum(p.numel() for p in self.net.parameters())}

    def task_boundary(self) -> None:
        """Task-agnostic: nothing changes at a boundary."""

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        cfg = self.config.impala
        valid, is_first = batch["valid"].bool(), batch["is_first"].bool()
        B, L = valid.shape
        assert L == self.config.batch_length + 1, f"batch: expected T+1 = {self.config.batch_length + 1} steps, got {L}"
        action, reward = batch["action"].float(), batch["reward"].float()
        logits, values = self.net(batch["obs"], action, reward)  # [B, T+1, A], [B, T+1]
        taken = action[:, 1:].argmax(-1)  # [B, T]
        exists = (valid[:, :-1] & valid[:, 1:] & ~is_first[:, 1:]).float()
        rewards = reward[:, 1:].clamp(-1, 1) if cfg.reward_clip else reward[:, 1:]
        discounts = cfg.discount * (1 - batch["is_terminal"][:, 1:].float())
        behaviour_logp = action_logp(batch["behaviour_logits"][:, :-1].float(), taken)
        target_logp = action_logp(logits[:, :-1], taken)
        vs, advantages = vtrace(behaviour_logp, target_logp.detach(), rewards, discounts,
                                values[:, :-1].detach(), values[:, -1].detach(), exists)
        pg = policy_gradient_loss(logits[:, :-1], taken, advantages, exists)
        baseline = baseline_loss(values[:, :-1], vs, exists)
        entropy = entropy_loss(logits[:, :-1], exists)
        loss = pg + cfg.baseline_cost * baseline + cfg.entropy * entropy
        steps = exists.sum().clamp(min=1)
        metrics = {"pg_loss": pg, "baseline_loss": baseline, "entropy": -entropy / steps,
                   "value": (values[:, :-1] * exists).sum() / steps,
                   "vtrace_target": (vs * exists).sum() / steps,
                   # where: a padded step's "action" may be one the behaviour never took (inf x 0)
                   "importance_ratio": torch.where(exists.bool(), torch.exp(target_logp - behaviour_logp),
                                                   0).sum() / steps}
        if "source" in batch:  # CLEAR: cloning towards what acted, on the replayed rows' steps
            replayed = valid & (batch["source"] == 1)[:, None]
            policy_cloning = policy_cloning_loss(batch["behaviour_logits"].float(), logits, replayed)
            value_cloning = value_cloning_loss(batch["behaviour_value"].float(), values, replayed)
            loss = loss + cfg.policy_cloning * policy_cloning + cfg.value_cloning * value_cloning
            metrics.update(policy_cloning_loss=policy_cloning, value_cloning_loss=value_cloning)
        metrics.update(loss=loss, grad_norm=self._step(loss))
        self.updates += 1
        return {k: float(v.detach()) for k, v in metrics.items()}

    def _step(self, loss: torch.Tensor) -> torch.Tensor:
        if not torch.isfinite(loss):  # before the step, so no weight is ever made non-finite
            raise FloatingPointError(f"non-finite impala loss at update {int(self.updates)}")
        optimizer = self.optimizers["impala"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = nn.utils.clip_grad_norm_(self.net.parameters(), self.config.impala.clip)
        optimizer.step()
        return norm
