"""The acting policy's step (learner/agent.py: traced by torch.jit, with fewer ops) returns the
same bits as the plain module code it replaced, kept here as `reference`: for the same weights,
state, observations and RNG state, the same states, actions and RNG state after, over steps
with resets, in both modes, at several batch sizes and across a weight reload. Its samplers,
which training uses too, give the old ones' bits (and gradients) on their own."""

import pytest
import torch
from torch.nn import functional as F

from learner.agent import Agent
from learner.behavior import choose
from learner.config import load
from learner.maths import sample_straight_through


# maths.unimix, maths.sample_straight_through and behavior.choose as of commit 9efa51d

def old_unimix(logits, mix):
    if mix == 0:
        return logits
    return torch.log((1 - mix) * torch.softmax(logits, -1) + mix / logits.shape[-1])


def old_sample(logits):
    probs = torch.softmax(logits, -1)
    u = torch.rand(probs.shape[:-1] + (1,), dtype=probs.dtype)
    index = (probs.detach().cumsum(-1) < u).sum(-1).clamp(max=probs.shape[-1] - 1)
    onehot = F.one_hot(index, probs.shape[-1]).to(probs.dtype)
    if not (torch.is_grad_enabled() and probs.requires_grad):
        return onehot
    return onehot + (probs - probs.detach())


def old_choose(logits, sample):
    index = torch.multinomial(logits.softmax(-1), 1).squeeze(-1) if sample else logits.argmax(-1)
    return F.one_hot(index, logits.shape[-1]).float()


@torch.no_grad()
def reference(policy, state, obs, is_first, evaluate):
    """Policy.forward as of commit 9efa51d, RSSM.img_step and obs_step inlined."""
    (latent, prev_action), rssm = state, policy.rssm
    keep = (~is_first.bool()).float().unsqueeze(-1)
    deter, stoch = latent["deter"] * keep, latent["stoch"] * keep.unsqueeze(-1)
    x = rssm.img_in_post(rssm.img_in_stoch(stoch.flatten(-2))
                         + rssm.img_in_action(prev_action * keep))
    deter = rssm.gru(x, deter)
    logits = rssm.obs_post(rssm.obs_deter(deter) + rssm.obs_embed(policy.encoder(obs)))
    logits = old_unimix(logits.unflatten(-1, (rssm.stoch, rssm.classes)), rssm.mix)
    post = {"deter": deter, "stoch": old_sample(logits), "logits": logits}
    actor = policy.task_actor if evaluate and policy.own_task_actor else policy.actor
    action = old_choose(old_unimix(actor(rssm.feat(post)), policy.mix), sample=not evaluate)
    return (post, action), action


def bits(x: torch.Tensor) -> torch.Tensor:
    """Floats as their bit patterns: -0.0 and 0.0 differ, as any two NaNs."""
    return x.view(torch.int32) if x.dtype == torch.float32 else x


def flat(state, action) -> list[torch.Tensor]:
    latent, prev_action = state
    return [latent["deter"], latent["stoch"], latent["logits"], prev_action, action]


# The actor bench's policy (actors/bench.py); a vector one with sharp posteriors of 31 classes,
# whose tiny probabilities show the unimix share at full precision (a float32 division mix / 31
# would round it differently: maths.unimix); an image one; a grid one with two actors.
CASES = {
    "minigrid3-cpu": (["minigrid3-cpu"], [], (7, 7, 3), "uint8", 7),
    "image": (["dreamerv3", "tiny"], [], (64, 64, 3), "uint8", 4),
    "vector": (["dreamerv3", "tiny"], ["model.classes=31"], (5,), "float32", 4),
    "p2e-separate": (["dreamerv2", "tiny", "p2e"], ["plan2explore.separate_policies=true"],
                     (7, 7, 3), "uint8", 5),
}


def make_obs(shape, dtype, n, gen):
    if dtype == "uint8":
        high = 256 if len(shape) == 3 and shape[0] >= 16 else 11  # pixels, or grid cells
        return torch.randint(0, high, (n, *shape), generator=gen, dtype=torch.uint8)
    return 3 * torch.randn(n, *shape, generator=gen)


@pytest.mark.parametrize("case", CASES)
def test_policy_step_gives_the_reference_bits(case):
    presets, overrides, shape, dtype, actions = CASES[case]
    config = load(presets, overrides)
    torch.manual_seed(0)
    policy = Agent(shape, dtype, actions, config).policy()
    if case == "vector":
        with torch.no_grad():
            policy.rssm.obs_post[-1].weight.mul_(30)
    # other weights, every tensor its own (fresh LayerNorms are all ones and zeros: a graph that
    # merged equal weights when traced would miss the reload of all but one of them)
    other = {k: v + torch.randn(v.shape) if v.is_floating_point() else v
             for k, v in Agent(shape, dtype, actions, config).policy().state_dict().items()}
    gen = torch.Generator().manual_seed(1)
    for phase, (n, evaluate) in enumerate([(4, False), (4, True), (1, False), (16, False),
                                           (4, False), (3, True)]):
        if phase == 4:  # the traced steps see weights loaded in place
            policy.load_acting_weights(other)
        steps = [(make_obs(shape, dtype, n, gen),
                  torch.ones(n, dtype=torch.bool) if t == 0 else torch.rand(n, generator=gen) < 0.3)
                 for t in range(6)]
        runs = []
        for step in (reference, lambda p, *a: p(*a)):
            torch.manual_seed(10 + phase)
            state, outs = policy.initial(n), []
            for obs, is_first in steps:
                state, action = step(policy, state, obs, is_first, evaluate)
                outs.append(([bits(x) for x in flat(state, action)], torch.get_rng_state()))
            runs.append(outs)
        for t, ((want, want_rng), (got, got_rng)) in enumerate(zip(*runs)):
            for name, w, g in zip(("deter", "stoch", "logits", "prev_action", "action"), want, got):
                assert w.dtype == g.dtype and torch.equal(w, g), (phase, t, name)
            assert torch.equal(want_rng, got_rng), (phase, t, "RNG state")
    assert policy.training  # tracing left the modules' mode as it was


@pytest.mark.parametrize("shape", [(4, 7), (1024, 5), (1, 31)])
def test_choose_gives_the_old_bits_and_draws(shape):
    """behavior.choose (also imagination's and IMPALA's) against multinomial and one_hot."""
    gen = torch.Generator().manual_seed(0)
    for seed in range(20):
        logits = 4 * torch.randn(shape, generator=gen)
        logits[0, 0] = -torch.inf  # a class that cannot be drawn
        for sample in (True, False):
            torch.manual_seed(seed)
            want = old_choose(logits, sample), torch.get_rng_state()
            torch.manual_seed(seed)
            got = choose(logits, sample), torch.get_rng_state()
            assert torch.equal(bits(want[0]), bits(got[0])) and torch.equal(want[1], got[1])


def test_sample_straight_through_gives_the_old_bits_and_gradients():
    gen = torch.Generator().manual_seed(0)
    for seed in range(20):
        logits = (8 * torch.randn(16, 4, 16, generator=gen)).requires_grad_()
        weight = torch.randn(16, 4, 16, generator=gen)
        results = []
        for sample in (old_sample, sample_straight_through):
            torch.manual_seed(seed)
            value = sample(logits)
            results.append((value, *torch.autograd.grad((value * weight).sum(), logits)))
        for want, got in zip(*results):
            assert torch.equal(bits(want), bits(got))


def test_a_policy_with_non_finite_weights_refuses_to_act():
    presets, overrides, shape, dtype, actions = CASES["minigrid3-cpu"]
    policy = Agent(shape, dtype, actions, load(presets, overrides)).policy()
    obs = make_obs(shape, dtype, 4, torch.Generator().manual_seed(0))
    policy(policy.initial(4), obs, torch.ones(4, dtype=torch.bool), False)  # traced, acts
    weights = {k: v.clone() for k, v in policy.state_dict().items()}
    weights["rssm.obs_embed.weight"][0, 0] = float("nan")
    policy.load_acting_weights(weights)
    with pytest.raises(FloatingPointError, match="not finite"):
        policy(policy.initial(4), obs, torch.ones(4, dtype=torch.bool), False)
