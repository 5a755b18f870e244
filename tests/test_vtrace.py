"""V-trace and the IMPALA / CLEAR losses (learner/vtrace.py) against hand-computed values, the
paper's closed form, and the on-policy limit."""

import math

import pytest
import torch

from learner.vtrace import (action_logp, baseline_loss, entropy_loss, policy_cloning_loss,
                            policy_gradient_loss, value_cloning_loss, vtrace)


def test_a_two_step_example_computed_by_hand():
    # ratios pi/mu = 0.5 and 2: rho = c = [0.5, 1] after clipping at 1
    mu = torch.tensor([[math.log(0.5), math.log(0.25)]])
    pi = torch.tensor([[math.log(0.25), math.log(0.5)]])
    rewards, discounts = torch.tensor([[1.0, 2.0]]), torch.tensor([[0.9, 0.9]])
    values, bootstrap = torch.tensor([[0.5, 1.0]]), torch.tensor([2.0])
    vs, adv = vtrace(mu, pi, rewards, discounts, values, bootstrap)
    # delta_1 = 1 * (2 + 0.9 * 2 - 1) = 2.8; delta_0 = 0.5 * (1 + 0.9 * 1 - 0.5) = 0.7
    # v_1 = 1 + 2.8; v_0 = 0.5 + 0.7 + 0.9 * 0.5 * 2.8
    torch.testing.assert_close(vs, torch.tensor([[2.46, 3.8]]))
    # adv_0 = 0.5 * (1 + 0.9 * 3.8 - 0.5); adv_1 = 1 * (2 + 0.9 * 2 - 1)
    torch.testing.assert_close(adv, torch.tensor([[1.96, 2.8]]))


def closed_form(mu, pi, rewards, discounts, values, bootstrap, rho_bar, c_bar):
    """The paper's eq. 1, summed term by term: v_s = V_s + sum_t (prod_i<t discount_i c_i) delta_t."""
    B, T = rewards.shape
    ratio = torch.exp(pi - mu)
    rho, c = ratio.clamp(max=rho_bar), ratio.clamp(max=c_bar)
    nxt = torch.cat([values[:, 1:], bootstrap[:, None]], 1)
    delta = rho * (rewards + discounts * nxt - values)
    vs = values.clone()
    for s in range(T):
        weight = torch.ones(B, dtype=torch.float64)
        for t in range(s, T):
            vs[:, s] += weight * delta[:, t]
            weight = weight * discounts[:, t] * c[:, t]
    return vs


@pytest.mark.parametrize("rho_bar,c_bar", [(1.0, 1.0), (2.0, 0.5), (0.7, 1.0)])
def test_the_recursion_equals_the_papers_sum(rho_bar, c_bar):
    g = torch.Generator().manual_seed(0)
    B, T = 3, 7
    mu, pi = torch.randn(B, T, generator=g, dtype=torch.float64), torch.randn(
        B, T, generator=g, dtype=torch.float64)
    rewards = torch.randn(B, T, generator=g, dtype=torch.float64)
    discounts = 0.95 * (torch.rand(B, T, generator=g, dtype=torch.float64) > 0.2)
    values = torch.randn(B, T, generator=g, dtype=torch.float64)
    bootstrap = torch.randn(B, generator=g, dtype=torch.float64)
    vs, _ = vtrace(mu, pi, rewards, discounts, values, bootstrap, rho_bar=rho_bar, c_bar=c_bar)
    torch.testing.assert_close(vs, closed_form(mu, pi, rewards, discounts, values, bootstrap,
                                               rho_bar, c_bar))


def test_on_policy_the_targets_are_n_step_returns_cut_at_episode_ends():
    g = torch.Generator().manual_seed(1)
    B, T, gamma = 4, 6, 0.9
    logp = torch.randn(B, T, generator=g, dtype=torch.float64)
    rewards = torch.randn(B, T, generator=g, dtype=torch.float64)
    terminal = torch.zeros(B, T, dtype=torch.float64)
    terminal[0, 2] = terminal[3, 5] = 1
    discounts = gamma * (1 - terminal)
    values = torch.randn(B, T, generator=g, dtype=torch.float64)
    bootstrap = torch.randn(B, generator=g, dtype=torch.float64)
    vs, adv = vtrace(logp, logp, rewards, discounts, values, bootstrap)
    returns = torch.empty(B, T, dtype=torch.float64)
    for b in range(B):
        for s in range(T):
            total, scale = 0.0, 1.0
            for t in range(s, T):
                total += scale * rewards[b, t]
                scale *= discounts[b, t]
            returns[b, s] = total + scale * bootstrap[b]
    torch.testing.assert_close(vs, returns)
    torch.testing.assert_close(vs[0, 2], rewards[0, 2])  # it ended there: nothing after counts
    next_returns = torch.cat([returns[:, 1:], bootstrap[:, None]], 1)
    torch.testing.assert_close(adv, rewards + discounts * next_returns - values)


def test_a_masked_transition_cuts_the_unroll_into_two_independent_ones():
    # Transition 2 joins an episode's last observation (truncated) to the next episode's first:
    # masked, the targets before it bootstrap from V_2, and those after it are unchanged.
    g = torch.Generator().manual_seed(3)
    B, T = 2, 6
    mu, pi, rewards, values = (torch.randn(B, T, generator=g, dtype=torch.float64) for _ in range(4))
    discounts = torch.full((B, T), 0.9, dtype=torch.float64)
    bootstrap = torch.randn(B, generator=g, dtype=torch.float64)
    mask = torch.ones(B, T)
    mask[:, 2] = 0
    vs, adv = vtrace(mu, pi, rewards, discounts, values, bootstrap, mask)
    head, _ = vtrace(mu[:, :2], pi[:, :2], rewards[:, :2], discounts[:, :2], values[:, :2],
                     values[:, 2])
    tail, tail_adv = vtrace(mu[:, 3:], pi[:, 3:], rewards[:, 3:], discounts[:, 3:], values[:, 3:],
                            bootstrap)
    torch.testing.assert_close(vs[:, :2], head)
    torch.testing.assert_close(vs[:, 3:], tail)
    torch.testing.assert_close(adv[:, 3:], tail_adv)
    torch.testing.assert_close(vs[:, 2], values[:, 2])  # its own target: its value
    assert (adv[:, 2] == 0).all()
    # whatever the masked transition's reward, nothing changes
    rewards[:, 2] = 1e6
    torch.testing.assert_close(vtrace(mu, pi, rewards, discounts, values, bootstrap, mask)[0], vs)


def test_masked_losses_ignore_the_masked_steps():
    g = torch.Generator().manual_seed(4)
    logits, behaviour = torch.randn(2, 3, 4, generator=g), torch.randn(2, 3, 4, generator=g)
    values, targets = torch.randn(2, 3, generator=g), torch.randn(2, 3, generator=g)
    actions = torch.randint(0, 4, (2, 3), generator=g)
    mask = torch.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    keep = mask.bool()
    cases = [
        (policy_gradient_loss, (logits, actions, targets), (logits[keep][None], actions[keep][None],
                                                            targets[keep][None])),
        (baseline_loss, (values, targets), (values[keep][None], targets[keep][None])),
        (entropy_loss, (logits,), (logits[keep][None],)),
        (policy_cloning_loss, (behaviour, logits), (behaviour[keep][None], logits[keep][None])),
        (value_cloning_loss, (targets, values), (targets[keep][None], values[keep][None])),
    ]
    for loss, full, kept in cases:
        torch.testing.assert_close(loss(*full, mask=mask), loss(*kept), msg=loss.__name__)
        assert loss(*full, mask=mask) != loss(*full), loss.__name__


def test_shapes_are_checked():
    x = torch.zeros(2, 3)
    with pytest.raises(AssertionError, match="bootstrap"):
        vtrace(x, x, x, x, x, torch.zeros(3))
    with pytest.raises(AssertionError, match="values"):
        vtrace(x, x, x, x, torch.zeros(3, 2), torch.zeros(2))


def test_losses_by_hand():
    logits = torch.log(torch.tensor([[[0.2, 0.8], [0.5, 0.5]]]))  # [B=1, T=2, A=2]
    actions = torch.tensor([[1, 0]])
    torch.testing.assert_close(action_logp(logits, actions), torch.log(torch.tensor([[0.8, 0.5]])))
    adv = torch.tensor([[2.0, -1.0]])
    expected = -(2 * math.log(0.8) - math.log(0.5))
    assert policy_gradient_loss(logits, actions, adv).item() == pytest.approx(expected)
    values, vs = torch.tensor([[1.0, 2.0]]), torch.tensor([[2.0, 0.0]])
    assert baseline_loss(values, vs).item() == pytest.approx(0.5 * (1 + 4))
    neg_entropy = 0.2 * math.log(0.2) + 0.8 * math.log(0.8) + math.log(0.5)
    assert entropy_loss(logits).item() == pytest.approx(neg_entropy)


def test_cloning_losses_are_zero_at_the_behaviour_and_pull_towards_it():
    g = torch.Generator().manual_seed(2)
    behaviour_logits = torch.randn(2, 5, 4, generator=g)
    behaviour_values = torch.randn(2, 5, generator=g)
    assert policy_cloning_loss(behaviour_logits, behaviour_logits.clone()).abs().item() < 1e-6
    assert value_cloning_loss(behaviour_values, behaviour_values.clone()).item() == 0.0

    logits = torch.randn(2, 5, 4, generator=g, requires_grad=True)
    values = torch.randn(2, 5, generator=g, requires_grad=True)
    kl = lambda l: (torch.softmax(behaviour_logits, -1) * (torch.log_softmax(behaviour_logits, -1)
                    - torch.log_softmax(l, -1))).sum()
    torch.testing.assert_close(policy_cloning_loss(behaviour_logits, logits), kl(logits))
    (policy_cloning_loss(behaviour_logits, logits) + value_cloning_loss(behaviour_values, values)).backward()
    with torch.no_grad():
        stepped_logits, stepped_values = logits - 0.1 * logits.grad, values - 0.1 * values.grad
        assert kl(stepped_logits) < kl(logits)
        assert ((stepped_values - behaviour_values).abs() < (values - behaviour_values).abs()).all()
    # no gradient reaches the stored behaviour
    stored = behaviour_logits.clone().requires_grad_()
    policy_cloning_loss(stored, logits).backward()
    assert stored.grad is None
