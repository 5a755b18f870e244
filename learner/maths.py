"""Pure tensor maths for the Dreamer learner: symlog, two-hot, categorical latents, KL losses,
lambda returns, return normalisation and Plan2Explore disagreement.

Shape convention: B batch, T time, H imagination horizon, N flattened start states, S latent
groups, C classes per group, K bins or ensemble members, D feature dim; `*` any leading dims.
"""

import torch
import torch.nn.functional as F
from torch import Tensor


def symlog(x: Tensor) -> Tensor:
    """sign(x) * log(1 + |x|), elementwise."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: Tensor) -> Tensor:
    """Inverse of `symlog`: sign(x) * (exp(|x|) - 1), elementwise."""
    return torch.sign(x) * torch.expm1(x.abs())


def twohot_bins(num: int = 255, low: float = -20.0, high: float = 20.0,
                device: torch.device | str | None = None) -> Tensor:
    """Evenly spaced bin centres [K] (in symlog space for rewards and values)."""
    return torch.linspace(low, high, num, device=device)


def _twohot_split(y: Tensor, bins: Tensor) -> tuple[Tensor, Tensor]:
    """(index of the bin below y [*], the weight [*] of the bin above it) over sorted bins [K].

    The weight is split linearly between the two neighbouring bins; values outside the range
    go entirely to the end bin.
    """
    y = y.detach()
    k = bins.shape[0]
    below = (torch.searchsorted(bins, y.contiguous(), right=True) - 1).clamp(0, k - 2)
    # Clamping the fraction to [0, 1] sends out-of-range values wholly to the end bin.
    frac = ((y - bins[below]) / (bins[below + 1] - bins[below])).clamp(0.0, 1.0)
    return below, frac


def twohot(y: Tensor, bins: Tensor) -> Tensor:
    """Two-hot encoding [*, K] of targets y [*] over sorted bins [K]; rows sum to 1."""
    below, frac = _twohot_split(y, bins)
    k, frac = bins.shape[0], frac.unsqueeze(-1)
    return (F.one_hot(below, k).to(bins.dtype) * (1 - frac)
            + F.one_hot(below + 1, k).to(bins.dtype) * frac)


def twohot_mean(logits: Tensor, bins: Tensor) -> Tensor:
    """Expected bin value [*] of logits [*, K] (in bin space; apply `symexp` afterwards)."""
    return torch.softmax(logits, -1) @ bins


def twohot_loss(logits: Tensor, y: Tensor, bins: Tensor) -> Tensor:
    """Cross-entropy [*] of logits [*, K] against the two-hot encoding of y [*] (bin space).

    No gradient flows into y.
    """
    # The two bins' log-probabilities gathered, not a dense [*, K] target: the same sum (the
    # other K - 2 terms are exact zeros) without building it (15 x 1024 x 255 in imagination).
    below, frac = _twohot_split(y, bins)
    logp = torch.log_softmax(logits, -1)
    pair = logp.gather(-1, torch.stack([below, below + 1], -1))
    return -(pair[..., 0] * (1 - frac) + pair[..., 1] * frac)


def unimix(logits: Tensor, mix: float = 0.01) -> Tensor:
    """Logits [*, C] of (1 - mix) * softmax(logits) + mix / C; identity when mix is 0."""
    if mix == 0:
        return logits
    # int(): torch.jit.trace (agent.Policy) records a size as a tensor, and mix / size would be
    # divided in float32; an int is a constant, divided in double as Python does.
    probs = (1 - mix) * torch.softmax(logits, -1) + mix / int(logits.shape[-1])
    return torch.log(probs)


def sample_straight_through(logits: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """One-hot sample [*, S, C] per group of Categorical(logits [*, S, C]).

    The forward value is the exact one-hot; the gradient is that of softmax(logits).
    The generator must live on the same device as the logits.
    """
    probs = torch.softmax(logits, -1)
    # Inverse-CDF sampling: one uniform per group (multinomial draws one exponential per class,
    # which was 10x slower here).
    # No generator argument unless one is given: torch.rand's generator overload takes only
    # concrete sizes, so under torch.compile a batch of a new size would fail to retrace.
    seeded = {} if generator is None else {"generator": generator}
    u = torch.rand(probs.shape[:-1] + (1,), device=probs.device, dtype=probs.dtype, **seeded)
    # The class: how many cumulative probabilities lie below u (the cumulative sum of
    # probabilities never decreases, so searchsorted counts them).
    index = torch.searchsorted(probs.detach().cumsum(-1), u).clamp(max=probs.shape[-1] - 1)
    onehot = torch.zeros_like(probs).scatter_(-1, index, 1.0)
    if not (torch.is_grad_enabled() and probs.requires_grad):
        return onehot
    # Parenthesised so the forward value is exactly the one-hot: (1 + p) - p need not be 1.
    return onehot + (probs - probs.detach())


def categorical_kl(lhs_logits: Tensor, rhs_logits: Tensor) -> Tensor:
    """KL(lhs || rhs) [*] of categorical logits [*, S, C], summed over S and C."""
    lhs_log = torch.log_softmax(lhs_logits, -1)
    rhs_log = torch.log_softmax(rhs_logits, -1)
    return (lhs_log.exp() * (lhs_log - rhs_log)).sum((-2, -1))


def masked_mean(x: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean of x [*], over the elements where mask [*] is 1 when given."""
    return x.mean() if mask is None else (x * mask).sum() / mask.sum().clamp(min=1)


def kl_balanced(post_logits: Tensor, prior_logits: Tensor, balance: float = 0.8,
               free: float = 0.0, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Balanced KL loss (DreamerV2's) of post/prior logits [*, S, C].

    loss = balance * max(free, mean KL(sg(post) || prior))
         + (1 - balance) * max(free, mean KL(post || sg(prior))).
    Returns (loss scalar, detached KL(post || prior) [*] for logging).
    """
    dyn = masked_mean(categorical_kl(post_logits.detach(), prior_logits), mask).clamp(min=free)
    rep = masked_mean(categorical_kl(post_logits, prior_logits.detach()), mask).clamp(min=free)
    kl = categorical_kl(post_logits, prior_logits).detach()
    return balance * dyn + (1 - balance) * rep, kl


def kl_free_bits(post_logits: Tensor, prior_logits: Tensor, free: float = 1.0,
               dyn_scale: float = 0.5, rep_scale: float = 0.1, mask: Tensor | None = None
               ) -> tuple[Tensor, Tensor]:
    """KL loss with free bits per element of [*] (DreamerV3's), of post/prior logits [*, S, C].

    loss = mean(dyn_scale * max(free, KL(sg(post) || prior))
              + rep_scale * max(free, KL(post || sg(prior)))).
    Returns (loss scalar, detached KL(post || prior) [*] for logging).
    """
    dyn = categorical_kl(post_logits.detach(), prior_logits).clamp(min=free)
    rep = categorical_kl(post_logits, prior_logits.detach()).clamp(min=free)
    kl = categorical_kl(post_logits, prior_logits).detach()
    return masked_mean(dyn_scale * dyn + rep_scale * rep, mask), kl


def lambda_return(reward: Tensor, cont: Tensor, value: Tensor, lam: float) -> Tensor:
    """TD(lambda) returns [H, N] from reward, cont, value [H+1, N] aligned with s_0..s_H.

    reward[t] is the reward for arriving at s_t, cont[t] the discount times the probability
    that s_t is not terminal, value[t] = v(s_t); index 0 of reward and cont is unused.
    R_H = value[H] and R_t = reward[t+1] + cont[t+1] * ((1 - lam) * value[t+1] + lam * R_{t+1}).
    """
    assert reward.shape == cont.shape == value.shape, (reward.shape, cont.shape, value.shape)
    assert reward.dim() >= 1 and reward.shape[0] >= 2, reward.shape
    returns = []
    last = value[-1]
    for t in reversed(range(reward.shape[0] - 1)):
        last = reward[t + 1] + cont[t + 1] * ((1 - lam) * value[t + 1] + lam * last)
        returns.append(last)
    return torch.stack(returns[::-1])


def imagined_targets(reward: Tensor, cont: Tensor, value: Tensor, lam: float, discount: float,
                     form: str = "next") -> tuple[Tensor, Tensor, Tensor]:
    """(critic targets [H], the actor's targets [H or H-1], loss weights [H+1]) from imagined
    reward, cont, value [H+1, N] (reward[t], cont[t] belong to arriving at s_t).

    next (DreamerV3): R_t = r_t+1 + c_t+1 ((1 - lam) v_t+1 + lam R_t+1); the actor's step t
    pairs R_t with v_t; weight_t = c_0 ... c_t / discount.
    arrival (DreamerV2, `common.lambda_return` and `ActorCritic.actor_loss`): R_t = r_t + c_t
    ((1 - lam) v_t+1 + lam R_t+1), so R_t counts the reward of arriving at s_t, and the actor's
    step t (t < H-1) pairs R_t+1 with v_t; weight_t = c_0 ... c_t-1.
    """
    assert form in ("next", "arrival"), form
    if form == "next":
        returns = lambda_return(reward, cont, value, lam)
        weight = torch.cumprod(cont, 0) / discount
        return returns, returns, weight
    # lambda_return reads reward and cont one step ahead: shifted, they are read at t.
    shift = lambda x: torch.cat([torch.zeros_like(x[:1]), x[:-1]])
    returns = lambda_return(shift(reward), shift(cont), value, lam)
    weight = torch.cumprod(torch.cat([torch.ones_like(cont[:1]), cont[:-1]]), 0)
    return returns, returns[1:], weight


def percentile_scale(returns: Tensor, low_high: Tensor | None, decay: float = 0.99,
                     p_low: float = 0.05, p_high: float = 0.95) -> tuple[Tensor, Tensor]:
    """DreamerV3 return scale from returns [*] (detached).

    low_high [2] is the previous EMA of the (p_low, p_high) percentiles, or None or zeros (none
    yet: a buffer starts at zeros) to start the EMA at the current ones. Returns (scale =
    max(1, high - low) scalar, new low_high [2]).
    """
    flat = returns.detach().reshape(-1).float()  # quantile takes no bf16 (precision=bf16)
    quantiles = torch.tensor([p_low, p_high], dtype=flat.dtype, device=flat.device)
    current = torch.quantile(flat, quantiles)
    if low_high is None:
        new = current
    else:  # a tensor test, not a Python branch on its value: compiled, it stays in the graph
        low_high = low_high.detach().to(current)
        new = torch.where(low_high.any(), decay * low_high + (1 - decay) * current, current)
    return (new[1] - new[0]).clamp(min=1.0), new


def disagreement(predictions: Tensor) -> Tensor:
    """Plan2Explore intrinsic reward [*]: std over ensemble members of predictions [K, *, D]
    (population std), averaged over D."""
    # The explicit form: torch's strided std over dim 0 was 5x slower on CPU.
    centred = predictions - predictions.mean(0)
    return centred.pow(2).mean(0).sqrt().mean(-1)
