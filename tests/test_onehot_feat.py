"""The behaviour loss's shortcuts against the plain computation they replace.

Imagined features are [deter, one-hot stoch]; `OneHotFeat` keeps the one-hot as indices and
`FeatLinear` sums weight columns instead of multiplying by zeros, and `ActorCritic.loss` reuses
the actor's imagination-time logits and one critic forward for its values and both critic
targets. The reference below is the loss as it was written before (dense features, each head
called for each use); the two must agree to float rounding, values and gradients alike.
"""

import pytest
import torch
from torch.nn import functional as F

from learner.maths import imagined_targets, percentile_scale
from learner.nets import GATHER_MIN_ROWS, FeatLinear, OneHotFeat, mlp
from tests.test_learner_model import imagination_setup as learner_model_setup

S, C, D = 4, 5, 3
ROWS = GATHER_MIN_ROWS + 10


def _onehot_feat(seed: int, lead=(ROWS,)) -> tuple[OneHotFeat, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    deter = torch.randn(*lead, D, generator=gen)
    stoch = F.one_hot(torch.randint(0, C, (*lead, S), generator=gen), C).float()
    return OneHotFeat(deter, stoch), torch.cat([deter, stoch.flatten(-2)], -1)


def test_feat_linear_sums_columns_without_a_gradient_and_multiplies_with_one():
    feat, dense = _onehot_feat(0, lead=(2, ROWS // 2 + 1))
    torch.manual_seed(0)
    layer = FeatLinear(D + S * C, 7)
    assert torch.equal(feat.dense(), dense) and feat.shape == dense.shape
    assert torch.equal(feat.index, (feat.stoch.argmax(-1) + torch.arange(S) * C))
    with torch.no_grad():
        assert feat.gathers(layer.weight)
        torch.testing.assert_close(layer(feat), layer(dense))
        assert not torch.equal(layer(feat), layer(dense))  # the other order: not bitwise
        small = feat[0][:GATHER_MIN_ROWS - 1]
        assert not small.gathers(layer.weight)
        assert torch.equal(layer(small), layer(small.dense()))
    assert not feat.gathers(layer.weight)  # a gradient wanted: the dense product
    assert torch.equal(layer(feat), layer(dense))
    torch.testing.assert_close(feat[1:].dense(), dense[1:])


def test_every_mlp_takes_onehot_feat():
    feat, dense = _onehot_feat(1)
    for layers in (0, 2):
        torch.manual_seed(0)
        net = mlp(D + S * C, 3, 8, layers, norm=True, act="silu")
        with torch.no_grad():
            torch.testing.assert_close(net(feat), net(dense))


def test_onehot_feat_refuses_indexing_past_the_first_dim():
    feat, _ = _onehot_feat(2, lead=(2, 6))
    with pytest.raises(TypeError, match="first dim"):
        feat[..., 0]


def imagination_setup(algo):
    """learner_model's, from a batch with enough valid steps for imagined products to sum columns."""
    setup = learner_model_setup(algo, b=8, t=40)
    assert setup[3] >= GATHER_MIN_ROWS
    return setup


def test_imagination_feeds_the_policy_the_dense_features():
    wm, ac, start, n = imagination_setup("dreamerv3")
    seen = []

    def policy(feat):
        seen.append(feat)
        return F.one_hot(torch.zeros(n, dtype=torch.long), ac.action_dim).float()

    with torch.no_grad():
        states, actions = wm.rssm.imagine(policy, start, ac.cfg.horizon)
        for t, feat in enumerate(seen):
            torch.testing.assert_close(feat.dense(), wm.rssm.feat({k: v[t] for k, v in states.items()}))
            # The prior from the gathered stoch input equals the dense one's.
            dense_next = wm.rssm.img_step({k: v[t] for k, v in states.items()},
                                          wm.rssm.img_in_action(actions[t]), sample=False)
            torch.testing.assert_close(dense_next["deter"], states["deter"][t + 1])


def _reference_loss(ac, world_model, start, start_cont, reward_fn):
    """ActorCritic.loss as first written: dense features, a forward per use. (`imagine` is
    shared; its column sums are checked against the dense img_step above.)"""
    cfg = ac.cfg
    with torch.no_grad():
        states, actions = world_model.rssm.imagine(lambda f: ac.act(f.dense()), start, cfg.horizon)
        feat = world_model.rssm.feat(states)
        reward = reward_fn(feat, actions)
        cont = cfg.discount * world_model.cont(feat)
        cont[0] = cfg.discount * start_cont
        value = (ac.slow_critic if cfg.critic_target == "slow" else ac.critic)(feat)
        returns, target, weight = imagined_targets(reward, cont, value, cfg.lam, cfg.discount,
                                                   cfg.returns)
        steps = target.shape[0]
        advantage = target - value[:steps]
        if cfg.return_norm:
            scale, _ = percentile_scale(returns, None)
            advantage = advantage / scale
        slow_value = ac.slow_critic(feat[:-1]) if cfg.slowreg else None
    logp_all = ac.logits(feat[:steps]).log_softmax(-1)
    logp = (logp_all * actions[:steps]).sum(-1)
    entropy = -(logp_all.exp() * logp_all).sum(-1)
    actor_loss = -(weight[:steps] * (logp * advantage + cfg.entropy * entropy)).mean()
    critic_loss = ac.critic.loss(feat[:-1], returns)
    if slow_value is not None:
        critic_loss = critic_loss + cfg.slowreg * ac.critic.loss(feat[:-1], slow_value)
    return actor_loss, (weight[:-1] * critic_loss).mean()


@pytest.mark.parametrize("algo,slowreg", [("dreamerv2", 0.0), ("dreamerv2", 0.5),
                                          ("dreamerv3", 1.0)])
def test_behavior_loss_equals_the_dense_reference(algo, slowreg):
    wm, ac, start, n = imagination_setup(algo)
    ac.cfg = ac.cfg.__class__({**ac.cfg.to_dict(), "slowreg": slowreg})
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():  # slow and fast critics apart, non-zero heads (dreamerv3 zeroes them)
        for p in [*ac.critic.parameters(), *ac.slow_critic.parameters(), *ac.actor.parameters()]:
            p.add_(0.3 * torch.randn(p.shape, generator=gen))
    start_cont = (torch.arange(n) % 3 != 0).float()
    reward_fn = lambda feat, actions: wm.reward(feat) + actions[..., 0]
    results = []
    for loss_fn in (ac.loss, lambda *a: _reference_loss(ac, *a)):
        ac.return_range.zero_()
        torch.manual_seed(11)  # the same draws for both imaginations
        actor_loss, critic_loss = loss_fn(wm, start, start_cont, reward_fn)[:2]
        actor_grads = torch.autograd.grad(actor_loss, list(ac.actor.parameters()))
        critic_grads = torch.autograd.grad(critic_loss, list(ac.critic.parameters()))
        results.append((actor_loss, critic_loss, actor_grads, critic_grads))
    (actor, critic, actor_grads, critic_grads), reference = results
    torch.testing.assert_close(actor, reference[0])
    torch.testing.assert_close(critic, reference[1])
    assert abs(float(critic.detach())) > 1e-3 and abs(float(actor.detach())) > 1e-4  # compared something
    for got, want in zip(actor_grads + critic_grads, reference[2] + reference[3]):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)


def test_under_bf16_autocast_the_column_sum_keeps_autocasts_dtype():
    feat, dense = _onehot_feat(3)
    torch.manual_seed(0)
    layer = FeatLinear(D + S * C, 7)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert feat.gathers(layer.weight)
        got, want = layer(feat), layer(dense)
    assert got.dtype == want.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), want.float(), rtol=2e-2, atol=2e-2)


def test_a_gradient_wanted_for_stoch_keeps_the_dense_product():
    feat, _ = _onehot_feat(4)
    frozen = FeatLinear(D + S * C, 7).requires_grad_(False)
    assert feat.gathers(frozen.weight)
    assert not OneHotFeat(feat.deter, feat.stoch.clone().requires_grad_()).gathers(frozen.weight)
