"""The agent: world model, actor-critic(s), Plan2Explore, optimisers, and one training step.

`Agent.update(batch)` reads top to bottom: world model, ensemble, then each actor-critic in
imagination from every valid posterior state of the batch. `Policy` is the acting part
(encoder, RSSM, actor) with explicit recurrent state, for actor workers.
"""

import warnings

import torch
from torch import nn

from learner.behavior import ActorCritic, Plan2Explore, choose
from learner.maths import disagreement, unimix
from learner.nets import copy_weights, initialise
from learner.world_model import WorldModel


class Policy(nn.Module):
    """policy(state, obs, is_first) -> (state, action); state = (latent, previous action).

    `actor` collects (samples); `evaluate=True` acts greedily with `task_actor`, the one
    trained on the task reward: the same actor unless Plan2Explore has its own
    (`plan2explore.separate_policies`), as DreamerV2's policy() in train and eval mode. With
    Plan2Explore it also carries the ensemble, so an actor can score each finished episode
    once for uncertainty sampling (`score`)."""

    prefill_at_random = True  # until the first weights arrive, workers act uniformly (prefill)

    def __init__(self, world_model: WorldModel, actor_critic: ActorCritic,
                 ensemble: Plan2Explore | None = None, task_actor_critic: ActorCritic | None = None):
        super().__init__()
        self.encoder, self.rssm = world_model.encoder, world_model.rssm
        self.actor, self.ensemble = actor_critic.actor, ensemble  # no critics: acting needs none
        self.own_task_actor = task_actor_critic is not None and task_actor_critic is not actor_critic
        if self.own_task_actor:
            self.task_actor = task_actor_critic.actor
        self.mix, self.action_dim = actor_critic.mix, actor_critic.action_dim
        self.traced = {}  # evaluate -> its step, traced at the first call (a dict: no submodule)

    def initial(self, batch: int) -> tuple[dict, torch.Tensor]:
        latent = self.rssm.initial(batch)
        return latent, torch.zeros(batch, self.action_dim, device=latent["deter"].device)

    @torch.inference_mode()
    def forward(self, state, obs: torch.Tensor, is_first: torch.Tensor, evaluate: bool = False):
        """obs [N, ...], is_first [N] -> (new state, one-hot action [N, A]): sampled from the
        collecting actor, or with `evaluate` the task actor's most likely action."""
        latent, prev_action = state
        inputs = (latent["deter"], latent["stoch"], prev_action, obs, is_first)
        if evaluate not in self.traced:
            self.traced[evaluate] = _trace(_Step(self, evaluate), inputs)
        deter, stoch, logits, action = self.traced[evaluate](*inputs)
        if not torch.isfinite(logits).all():  # what torch.multinomial's checks used to catch
            raise FloatingPointError("the policy's latent logits are not finite: non-finite "
                                     "weights or observations")
        return ({"deter": deter, "stoch": stoch, "logits": logits}, action), action

    def step(self, deter, stoch, prev_action, obs, is_first, evaluate: bool):
        """forward on plain tensors, what is traced: -> (deter, stoch, logits, action)."""
        keep = (~is_first.bool()).float().unsqueeze(-1)
        latent = {"deter": deter * keep, "stoch": stoch * keep.unsqueeze(-1)}
        prior = self.rssm.img_step(latent, self.rssm.img_in_action(prev_action * keep), sample=False)
        post = self.rssm.obs_step(prior, self.rssm.obs_embed(self.encoder(obs)))
        actor = self.task_actor if evaluate and self.own_task_actor else self.actor
        action = choose(unimix(actor(self.rssm.feat(post)), self.mix), sample=not evaluate)
        return post["deter"], post["stoch"], post["logits"], action

    def act(self, state, steps: dict[str, torch.Tensor], evaluate: bool = False):
        """The workers' and evaluator's call: steps {obs [N, ...], is_first [N], reward [N]} ->
        (state, action, extras); Dreamer records nothing beside the episode ({})."""
        state, action = self(state, steps["obs"], steps["is_first"], evaluate)
        return state, action, {}

    def load_acting_weights(self, state: dict[str, torch.Tensor]) -> None:
        copy_weights(self, state)

    @torch.inference_mode()
    def score(self, obs: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor) -> float:
        """An episode's (obs [T, ...], action [T, A], is_first [T]) ensemble disagreement,
        summed over its transitions and divided by their number."""
        if self.ensemble is None:
            raise ValueError("score: the policy has no Plan2Explore ensemble (plan2explore.enabled)")
        if len(obs) < 2:
            return 0.0
        post, _ = self.rssm.observe(self.encoder(obs[None]), action[None].float(), is_first[None])
        feat = self.rssm.feat(post)[0]
        return float(disagreement(self.ensemble(feat[:-1], action[1:].float())).mean())


class _Step(nn.Module):
    """Policy.step in one mode, as a module for torch.jit.trace (which then shares its weights)."""

    def __init__(self, policy: Policy, evaluate: bool):
        super().__init__()
        self.policy, self.evaluate = policy, evaluate

    def forward(self, *inputs):
        return self.policy.step(*inputs, self.evaluate)


def _trace(step: _Step, inputs: tuple) -> torch.jit.ScriptModule:
    """The step as a TorchScript graph: the same aten ops (the same bits; no fusion on the CPU)
    without Python per op. Batch sizes stay free; the device, the dtypes and sizes that Python
    arithmetic turns into a number (maths.unimix) are the first call's constants. Tracing runs
    the step once, on a forked RNG so the caller's draws are not consumed. Not frozen: freezing
    makes the weights constants and merges equal ones (every fresh LayerNorm's ones and zeros),
    so weights loaded in place later would reach only one of each merged group; the traced
    graph looks each parameter up, the module's own tensors."""
    with torch.random.fork_rng(devices=[]), warnings.catch_warnings():
        warnings.filterwarnings("ignore", "`torch.jit.", DeprecationWarning)  # torch 2.13
        # Sizes turned into constants: maths.unimix's on purpose, torch's own input checks
        # (group_norm's batch size); tests/test_policy_step.py checks the bits.
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        return torch.jit.trace(step, inputs, check_trace=False)


def sequence_starts(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The batch with every sequence's first step marked is_first [B, T]: a sequence sampled
    from mid-episode starts from the zero state, so its first action (which led from a state
    the sequence does not hold) is zeroed too, as at an episode start (sheeprl's rule)."""
    is_first = batch["is_first"].clone()
    is_first[:, 0] = True
    return {**batch, "is_first": is_first}


def _adam(params, lr: float, eps: float) -> torch.optim.Adam:
    # foreach: one call per step for all tensors, also on the CPU (torch's default there is a
    # Python loop per tensor); the same arithmetic, bit for bit.
    return torch.optim.Adam(params, lr=lr, eps=eps, foreach=True)


class Agent(nn.Module):
    def __init__(self, obs_shape: tuple[int, ...], obs_dtype: str, action_dim: int, config):
        super().__init__()
        self.config = config
        wm, bc, p2e = config.world_model, config.behavior, config.plan2explore
        self.world_model = WorldModel(obs_shape, obs_dtype, action_dim, config)
        feat = self.world_model.rssm.feat_dim
        self.task_behavior = ActorCritic(feat, action_dim, config)
        self.explore = None
        self.explore_behavior = None
        if p2e.enabled:
            stoch = config.model.stoch * config.model.classes
            self.explore = Plan2Explore(feat, action_dim, stoch, config)
            if p2e.separate_policies:
                self.explore_behavior = ActorCritic(feat, action_dim, config)
        behaviors = [b for b in (self.task_behavior, self.explore_behavior) if b is not None]
        self.optimizers = {"world_model": _adam(self.world_model.parameters(), wm.lr, wm.eps)}
        for name, b in zip(("task", "explore"), behaviors):
            self.optimizers[f"{name}_actor"] = _adam(b.actor.parameters(), bc.actor_lr, bc.eps)
            self.optimizers[f"{name}_critic"] = _adam(b.critic.parameters(), bc.critic_lr, bc.eps)
        if self.explore is not None:
            self.optimizers["ensemble"] = _adam(self.explore.parameters(), p2e.lr, wm.eps)
        initialise(self, config.model.init)
        for b in behaviors:  # the slow critics start as copies of the re-initialised critics
            b.slow_critic.load_state_dict(b.critic.state_dict())
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        self.anchor: dict[str, torch.Tensor] | None = None  # L2 baseline: previous task's weights
        if config.compile != "none":
            self._compile_losses(behaviors, config.compile)

    def _compile_losses(self, behaviors: list[ActorCritic], backend: str) -> None:
        """torch.compile of the world-model and actor-critic losses (inductor: on the CPU too),
        in place: the modules, their state_dict keys and the acting policy stay as they are."""
        # inductor's own random kernels would draw other numbers than eager torch's from the
        # same seed; with the fallback a compiled update samples what an eager one does
        import torch._inductor.config as inductor  # noqa: PLC0415 (loads inductor only when asked)
        inductor.fallback_random = True
        self.world_model.loss = torch.compile(self.world_model.loss, backend=backend)
        for behavior in behaviors:
            behavior.loss = torch.compile(behavior.loss, backend=backend)

    def acting_behavior(self) -> ActorCritic:
        """The policy that explores (and collects data): Plan2Explore's when it has its own."""
        return self.explore_behavior or self.task_behavior

    def policy(self) -> Policy:
        """Acting weights for both roles: workers collect with it, the evaluator evaluates."""
        return Policy(self.world_model, self.acting_behavior(), self.explore, self.task_behavior)

    def sources(self) -> list[tuple[str, int, int]]:
        """(table, rows, sequence length) of a batch: sequences of the default table."""
        return [("", self.config.batch_size, self.config.batch_length)]

    def num_parameters(self) -> dict[str, int]:
        parts = {"world_model": self.world_model, "task_behavior": self.task_behavior,
                 "explore_behavior": self.explore_behavior, "ensemble": self.explore}
        return {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items() if m is not None}

    # ----- the training step

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One training step on a replay batch; returns its metrics."""
        batch = sequence_starts(batch)
        metrics, post = self.world_model_step(batch)

        mask = batch["valid"].bool() if "valid" in batch else torch.ones_like(batch["is_first"]).bool()
        if self.explore is not None:
            loss = self.explore.loss(post, batch["action"].float(), mask & ~batch["is_first"],
                                     self.world_model.rssm.feat)
            metrics.update(ensemble_loss=loss,
                           ensemble_grad_norm=self._step(("ensemble", loss, self.explore))[0])

        keep = mask.reshape(-1)
        start = {k: v.detach().flatten(0, 1)[keep] for k, v in post.items()}
        start_cont = 1.0 - batch["is_terminal"].float().reshape(-1)[keep]
        for name, behavior, reward_fn in self._behaviors():
            actor_loss, critic_loss, ac_metrics = behavior.loss(
                self.world_model, start, start_cont, reward_fn)
            metrics.update({f"{name}_{k}": v for k, v in ac_metrics.items()})
            metrics[f"{name}_actor_loss"] = actor_loss
            metrics[f"{name}_critic_loss"] = critic_loss
            metrics[f"{name}_actor_grad_norm"], metrics[f"{name}_critic_grad_norm"] = self._step(
                (f"{name}_actor", actor_loss + self._l2(f"{name}_behavior.actor."), behavior.actor),
                (f"{name}_critic", critic_loss + self._l2(f"{name}_behavior.critic."),
                 behavior.critic))
            behavior.update_slow_critic()
        self.updates += 1
        return {k: float(v.detach()) for k, v in metrics.items()}

    def world_model_step(self, batch: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict]:
        """The world model's part of `update` on a batch whose sequences start is_first: its
        loss and optimiser step; (metrics, posterior states [B, T, ...])."""
        loss, metrics, post = self.world_model.loss(batch)
        loss = loss + self._l2("world_model.")
        metrics.update(world_model_loss=loss,
                       world_model_grad_norm=self._step(("world_model", loss, self.world_model))[0])
        return metrics, post

    def _behaviors(self):
        """(name, actor-critic, reward_fn) for each policy being trained this step."""
        wm, p2e = self.world_model, self.config.plan2explore
        extrinsic = lambda feat, actions: wm.reward(feat)
        if self.explore is None:
            return [("task", self.task_behavior, extrinsic)]
        intrinsic = lambda feat, actions: self.explore.intrinsic(feat, actions)
        # The explorer's reward, as DreamerV2's Plan2Explore._intr_reward (expl_intr_scale and
        # expl_extr_scale); with separate policies the task actor learns the task reward alone.
        mixed = lambda feat, actions: (p2e.intrinsic * intrinsic(feat, actions)
                                       + p2e.extrinsic * extrinsic(feat, actions))
        if self.explore_behavior is None:
            return [("task", self.task_behavior, mixed)]
        return [("task", self.task_behavior, extrinsic), ("explore", self.explore_behavior, mixed)]

    def _step(self, *parts: tuple[str, torch.Tensor, nn.Module]) -> list[torch.Tensor]:
        """(optimiser name, loss, module) for modules with disjoint parameters whose losses
        depend on no other part's parameters: one backward pass through the sum (each module's
        gradients are those of its own loss), then each module's clip and step; the norms."""
        for name, loss, _ in parts:  # before any step, so no weight is ever made non-finite
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite {name} loss at update {int(self.updates)}")
        for name, _, _ in parts:
            self.optimizers[name].zero_grad(set_to_none=True)
        sum(loss for _, loss, _ in parts).backward()
        norms = []
        for name, _, module in parts:
            clip = self.config.world_model.clip if name in ("world_model", "ensemble") \
                else self.config.behavior.clip
            norms.append(nn.utils.clip_grad_norm_(module.parameters(), clip, foreach=True))
            decay = self.config.model.weight_decay
            if decay:  # DreamerV2's: w <- (1 - wd) w before the Adam step, not scaled by the lr
                with torch.no_grad():
                    torch._foreach_mul_([p for p in module.parameters()], 1.0 - decay)
            self.optimizers[name].step()
        return norms

    # ----- the task-aware L2 baseline

    def task_boundary(self) -> None:
        """Snapshots the weights; from now on the L2 penalty pulls towards them."""
        if self.config.l2.enabled:
            self.anchor = {k: v.detach().clone() for k, v in self.named_parameters()}

    def _l2(self, prefix: str) -> torch.Tensor:
        if self.anchor is None:
            return torch.zeros((), device=self.updates.device)
        return self.config.l2.lam * sum(
            (p - self.anchor[k]).pow(2).sum() for k, p in self.named_parameters()
            if k.startswith(prefix) and p.requires_grad)
