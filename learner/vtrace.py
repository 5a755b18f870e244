"""Pure tensor maths for the IMPALA and CLEAR learners: V-trace targets and the losses.

Shape convention as in `learner.maths`: B batch (unrolls), T time (transitions of an unroll),
A actions. Every input is batch-major, [B, T] or [B, T, A]; `bootstrap` is [B], the value of the
state after an unroll's last transition. `discounts` [B, T] is gamma * (1 - terminal): zero
where transition t ended its episode, so nothing is bootstrapped across an episode's end.
`mask` [B, T] (1: the transition exists) drops padding and the step from one episode's last
observation to the next one's first: a dropped transition adds nothing to any target and its
own target is its value, so the transition before it bootstraps from that value (truncation).

V-trace (Espeholt et al. 2018, eq. 1), as its recursion:
    v_t = V_t + delta_t + discount_t * c_t * (v_t+1 - V_t+1),
    delta_t = rho_t * (r_t + discount_t * V_t+1 - V_t),
    rho_t = min(rho_bar, pi_t / mu_t),  c_t = min(c_bar, pi_t / mu_t),
with v_T = V_T = bootstrap. The policy gradient's advantage is
    min(pg_rho_bar, pi_t / mu_t) * (r_t + discount_t * v_t+1 - V_t).
The losses are sums over B and T, as in torchbeast's monobeast (which CORA's IMPALA is), so
their learning rates carry over.
"""

import torch
import torch.nn.functional as F
from torch import Tensor


def vtrace(behaviour_logp: Tensor, target_logp: Tensor, rewards: Tensor, discounts: Tensor,
           values: Tensor, bootstrap: Tensor, mask: Tensor | None = None, rho_bar: float = 1.0,
           c_bar: float = 1.0, pg_rho_bar: float = 1.0) -> tuple[Tensor, Tensor]:
    """(vs [B, T], pg_advantages [B, T]) from the log-probabilities [B, T] of the actions taken
    under the behaviour (mu) and target (pi) policies. No gradient flows through either."""
    B, T = rewards.shape
    mask = torch.ones_like(rewards) if mask is None else mask.to(rewards.dtype)
    for name, x in (("behaviour_logp", behaviour_logp), ("target_logp", target_logp),
                    ("discounts", discounts), ("values", values), ("mask", mask)):
        assert x.shape == (B, T), f"{name}: expected [B, T] = {[B, T]}, got {list(x.shape)}"
    assert bootstrap.shape == (B,), f"bootstrap: expected [B] = [{B}], got {list(bootstrap.shape)}"
    with torch.no_grad():
        ratio = torch.exp(target_logp - behaviour_logp)
        rho, c = ratio.clamp(max=rho_bar), ratio.clamp(max=c_bar)
        discounts = discounts * mask
        next_values = torch.cat([values[:, 1:], bootstrap[:, None]], 1)
        deltas = mask * rho * (rewards + discounts * next_values - values)
        correction = torch.zeros_like(bootstrap)  # v_t+1 - V_t+1, from the end backwards
        corrections = []
        for t in reversed(range(T)):
            correction = deltas[:, t] + discounts[:, t] * c[:, t] * correction
            corrections.append(correction)
        vs = values + torch.stack(corrections[::-1], 1)
        next_vs = torch.cat([vs[:, 1:], bootstrap[:, None]], 1)
        advantages = mask * ratio.clamp(max=pg_rho_bar) * (rewards + discounts * next_vs - values)
    return vs, advantages


def action_logp(logits: Tensor, actions: Tensor) -> Tensor:
    """Log-probability [B, T] of integer actions [B, T] under logits [B, T, A]."""
    return torch.log_softmax(logits, -1).gather(-1, actions[..., None]).squeeze(-1)


def _total(x: Tensor, mask: Tensor | None) -> Tensor:
    return (x if mask is None else x * mask.to(x.dtype)).sum()


def policy_gradient_loss(logits: Tensor, actions: Tensor, advantages: Tensor,
                         mask: Tensor | None = None) -> Tensor:
    """-sum(advantage * log pi(a)): REINFORCE with V-trace's (constant) advantages."""
    return -_total(action_logp(logits, actions) * advantages.detach(), mask)


def baseline_loss(values: Tensor, vs: Tensor, mask: Tensor | None = None) -> Tensor:
    """0.5 * sum((vs - V)^2): the value function regressed to the V-trace targets."""
    return 0.5 * _total((vs.detach() - values) ** 2, mask)


def entropy_loss(logits: Tensor, mask: Tensor | None = None) -> Tensor:
    """sum(pi log pi): the negative entropy, so adding it (times a cost) raises the entropy."""
    return _total((torch.softmax(logits, -1) * torch.log_softmax(logits, -1)).sum(-1), mask)


def policy_cloning_loss(behaviour_logits: Tensor, logits: Tensor, mask: Tensor | None = None
                        ) -> Tensor:
    """CLEAR's policy cloning, sum over steps of KL(mu || pi): zero when pi = mu, and its
    gradient moves pi towards the stored behaviour policy mu."""
    kl = F.kl_div(torch.log_softmax(logits, -1), torch.log_softmax(behaviour_logits, -1).detach(),
                  reduction="none", log_target=True).sum(-1)
    return _total(kl, mask)


def value_cloning_loss(behaviour_values: Tensor, values: Tensor, mask: Tensor | None = None
                       ) -> Tensor:
    """CLEAR's value cloning: sum((V - V_stored)^2)."""
    return _total((values - behaviour_values.detach()) ** 2, mask)
