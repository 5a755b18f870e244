"""The recurrent state-space model: deterministic GRU state plus categorical latents.

A state is a dict {"deter": [*, D], "stoch": [*, S, C] one-hot, "logits": [*, S, C]}.
Data layout (one step t of a replay sequence): obs[t] is what the agent saw, action[t] the
action that led to it (zeros at is_first), reward[t] the reward for arriving at it. So

    prior_t = img_step(post_{t-1}, action[t]);   post_t = posterior(prior_t, embed[t])

and is_first[t] resets the state and the action before step t is applied.
"""

import torch
from torch import nn

from learner.maths import sample_straight_through, unimix
from learner.nets import ACTIVATIONS, LayerNormGRU, OneHotFeat, dense, onehot_linear


class RSSM(nn.Module):
    def __init__(self, action_dim: int, embed_dim: int, model):
        super().__init__()
        d, s, c, u = model.deter, model.stoch, model.classes, model.hidden
        self.deter, self.stoch, self.classes, self.mix = d, s, c, model.unimix
        norm, act = model.norm, model.act
        # Inputs are split into per-source linears so the parts that do not depend on the
        # recurrence (actions, embeddings) are projected for all T at once outside the loop.
        self.img_in_stoch = nn.Linear(s * c, u, bias=False)
        self.img_in_action = nn.Linear(action_dim, u, bias=not norm)
        self.img_in_post = nn.Sequential(*([nn.LayerNorm(u)] if norm else []), ACTIVATIONS[act]())
        self.gru = LayerNormGRU(u, d)
        self.prior_net = nn.Sequential(dense(d, u, norm, act), nn.Linear(u, s * c))
        self.obs_deter = nn.Linear(d, u, bias=False)
        self.obs_embed = nn.Linear(embed_dim, u, bias=not norm)
        self.obs_post = nn.Sequential(*([nn.LayerNorm(u)] if norm else []), ACTIVATIONS[act](),
                                      nn.Linear(u, s * c))

    @property
    def feat_dim(self) -> int:
        return self.deter + self.stoch * self.classes

    def initial(self, batch: int, device=None) -> dict[str, torch.Tensor]:
        device = device or self.img_in_stoch.weight.device
        zeros = torch.zeros(batch, self.stoch, self.classes, device=device)
        return {"deter": torch.zeros(batch, self.deter, device=device), "stoch": zeros,
                "logits": zeros}

    @staticmethod
    def feat(state: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat([state["deter"], state["stoch"].flatten(-2)], -1)

    @staticmethod
    def onehot_feat(state: dict[str, torch.Tensor]) -> OneHotFeat:
        """feat(state) as OneHotFeat; only for states whose stoch is an exact one-hot (samples
        without a gradient path: imagined states, detached posteriors)."""
        return OneHotFeat(state["deter"], state["stoch"])

    def _latent(self, logits: torch.Tensor) -> dict[str, torch.Tensor]:
        logits = unimix(logits.unflatten(-1, (self.stoch, self.classes)), self.mix)
        return {"stoch": sample_straight_through(logits), "logits": logits}

    def img_step(self, state: dict, action_in: torch.Tensor, sample: bool = True,
                 feat: OneHotFeat | None = None) -> dict[str, torch.Tensor]:
        """Prior of the next state; `action_in` is img_in_action(action), [*, U]. Without
        `sample` only deter is computed: when a posterior follows, the prior's sample is unused.
        `feat`, the state's OneHotFeat, may sum the stoch input's columns (`gathers`)."""
        weight = self.img_in_stoch.weight
        stoch_in = (onehot_linear(feat.index, weight.to(action_in.dtype))  # autocast's dtype
                    if feat is not None and feat.gathers(weight)
                    else self.img_in_stoch(state["stoch"].flatten(-2)))
        x = self.img_in_post(stoch_in + action_in)
        deter = self.gru(x, state["deter"])
        if not sample:
            return {"deter": deter}
        return {"deter": deter, **self._latent(self.prior_net(deter))}

    def prior_logits(self, deter: torch.Tensor) -> torch.Tensor:
        """Prior logits [*, S, C] for deterministic states [*, D] (batched after observe)."""
        return unimix(self.prior_net(deter).unflatten(-1, (self.stoch, self.classes)), self.mix)

    def obs_step(self, prior: dict, embed_in: torch.Tensor) -> dict[str, torch.Tensor]:
        """Posterior given the prior; `embed_in` is obs_embed(embed), [*, U]."""
        logits = self.obs_post(self.obs_deter(prior["deter"]) + embed_in)
        return {"deter": prior["deter"], **self._latent(logits)}

    def observe(self, embed: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor,
                state: dict | None = None) -> tuple[dict, dict]:
        """Posteriors and priors for a sequence: embed [B, T, E], action [B, T, A],
        is_first [B, T] -> (post, prior), each a state dict of [B, T, ...]; the priors carry
        deter and logits (their samples are never needed)."""
        batch, steps = embed.shape[:2]
        assert action.shape[:2] == (batch, steps) and is_first.shape == (batch, steps), \
            (embed.shape, action.shape, is_first.shape)
        state = state or self.initial(batch, embed.device)
        keep = (~is_first.bool()).float().unsqueeze(-1)  # [B, T, 1]
        action_in = self.img_in_action(action * keep)
        embed_in = self.obs_embed(embed)
        posts = []
        for t in range(steps):
            k = keep[:, t]  # the initial state is all zeros, so a reset is a multiply
            state = {"deter": state["deter"] * k, "stoch": state["stoch"] * k.unsqueeze(-1)}
            state = self.obs_step(self.img_step(state, action_in[:, t], sample=False),
                                  embed_in[:, t])
            posts.append(state)
        post = {k: torch.stack([s[k] for s in posts], 1) for k in posts[0]}
        return post, {"deter": post["deter"], "logits": self.prior_logits(post["deter"])}

    def imagine(self, policy, start: dict[str, torch.Tensor], horizon: int
                ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Rolls the prior forward from start states [N, ...] (samples: exact one-hots) with
        actions from policy(OneHotFeat [N, F]) -> one-hot [N, A]. Returns states [H+1, N, ...]
        (index 0 the start) and actions [H+1, N, A], action[t] taken in state t (the last one
        unused)."""
        state = {k: start[k] for k in ("deter", "stoch", "logits")}
        states, actions = [state], []
        for _ in range(horizon):
            feat = self.onehot_feat(state)
            action = policy(feat)
            actions.append(action)
            state = self.img_step(state, self.img_in_action(action), feat=feat)
            states.append(state)
        actions.append(torch.zeros_like(actions[-1]))
        return {k: torch.stack([s[k] for s in states]) for k in state}, torch.stack(actions)
