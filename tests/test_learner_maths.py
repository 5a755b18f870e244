"""learner.maths against hand-computed values and explicit autograd formulas."""

import math

import pytest
import torch

from learner.maths import (categorical_kl, disagreement, imagined_targets, kl_balanced, kl_free_bits, lambda_return,
                           percentile_scale, sample_straight_through, symexp, symlog, twohot,
                           twohot_bins, twohot_loss, twohot_mean, unimix)

LN3 = math.log(3.0)


def close(actual, expected, **kwargs):
    expected = torch.as_tensor(expected, dtype=actual.dtype)
    torch.testing.assert_close(actual, expected, **kwargs)


# --- symlog ---------------------------------------------------------------------------------

def test_symlog_symexp_round_trip():
    x = torch.linspace(-1e4, 1e4, 20001, dtype=torch.float32)
    torch.testing.assert_close(symexp(symlog(x)), x, rtol=1e-5, atol=1e-6)
    close(symlog(torch.tensor([0.0, math.e - 1, -(math.e - 1)])), [0.0, 1.0, -1.0])


# --- two-hot --------------------------------------------------------------------------------

def test_twohot_on_bin_between_bins_and_out_of_range():
    bins = twohot_bins(5, -2.0, 2.0)  # [-2, -1, 0, 1, 2]
    close(bins, [-2.0, -1.0, 0.0, 1.0, 2.0])
    encoded = twohot(torch.tensor([1.0, 2.0, -2.0, 0.3, -1.7, 7.0, -9.0]), bins)
    close(encoded, [[0, 0, 0, 1, 0],
                    [0, 0, 0, 0, 1],
                    [1, 0, 0, 0, 0],
                    [0, 0, 0.7, 0.3, 0],
                    [0.7, 0.3, 0, 0, 0],
                    [0, 0, 0, 0, 1],
                    [1, 0, 0, 0, 0]])


def test_twohot_rows_sum_to_one_and_keep_leading_shape():
    bins = twohot_bins()
    y = torch.randn(4, 6, generator=torch.Generator().manual_seed(0)) * 15
    encoded = twohot(y, bins)
    assert encoded.shape == (4, 6, 255)
    close(encoded.sum(-1), torch.ones(4, 6))
    assert (encoded >= 0).all() and ((encoded > 0).sum(-1) <= 2).all()


def test_twohot_mean_round_trip():
    bins = twohot_bins()
    y = torch.rand(2000, generator=torch.Generator().manual_seed(1)) * 39.8 - 19.9
    recovered = twohot_mean(torch.log(twohot(y, bins)), bins)
    torch.testing.assert_close(recovered, y, rtol=0, atol=1e-4)


def test_twohot_mean_symexp_round_trip_of_rewards():
    bins = twohot_bins()
    rewards = torch.tensor([-1000.0, -3.5, -1.0, 0.0, 0.01, 0.5, 1.0, 42.0, 1e5])
    decoded = symexp(twohot_mean(torch.log(twohot(symlog(rewards), bins)), bins))
    torch.testing.assert_close(decoded, rewards, rtol=1e-4, atol=1e-4)


def test_twohot_loss_hand_formula_and_no_target_gradient():
    bins = torch.tensor([0.0, 1.0, 2.0])
    logits = torch.tensor([1.0, 2.0, 3.0], requires_grad=True)
    y = torch.tensor(1.25, requires_grad=True)  # weights [0, 0.75, 0.25]
    loss = twohot_loss(logits, y, bins)
    lse = math.log(math.e ** 1 + math.e ** 2 + math.e ** 3)
    close(loss, -(0.75 * (2 - lse) + 0.25 * (3 - lse)))
    loss.backward()
    assert y.grad is None
    softmax = [math.exp(v - lse) for v in (1, 2, 3)]
    close(logits.grad, [softmax[0], softmax[1] - 0.75, softmax[2] - 0.25])


def test_twohot_loss_equals_the_dense_cross_entropy_exactly():
    """The loss gathers two bins; the dense two-hot target gives the same bits, and gradients."""
    bins = twohot_bins()
    gen = torch.Generator().manual_seed(0)
    logits = (3 * torch.randn(15, 64, 255, generator=gen)).requires_grad_()
    y = torch.cat([25 * torch.randn(15, 63, generator=gen), torch.full((15, 1), 30.0)], 1)
    y[0, :3] = bins[:3]  # exactly on bin centres, the first among them
    dense = -(twohot(y, bins) * torch.log_softmax(logits, -1)).sum(-1)
    (dense_grad,) = torch.autograd.grad(dense.sum(), logits)
    gathered = twohot_loss(logits, y, bins)
    (gathered_grad,) = torch.autograd.grad(gathered.sum(), logits)
    torch.testing.assert_close(gathered, dense, rtol=0, atol=0)
    torch.testing.assert_close(gathered_grad, dense_grad, rtol=0, atol=0)


# --- unimix and straight-through sampling ----------------------------------------------------

def test_unimix_floor_sum_and_identity():
    logits = torch.tensor([[10.0, -10.0, -20.0, 0.0], [0.0, 0.0, 0.0, 50.0]])
    probs = torch.softmax(unimix(logits, 0.01), -1)
    assert (probs >= 0.01 / 4 - 1e-7).all()
    close(probs.sum(-1), torch.ones(2))
    close(probs, 0.99 * torch.softmax(logits, -1) + 0.0025)
    assert torch.equal(unimix(logits, 0.0), logits)


def test_straight_through_forward_is_one_hot_and_gradient_is_softmax():
    logits = torch.randn(3, 5, 4, generator=torch.Generator().manual_seed(2), requires_grad=True)
    w = torch.randn(3, 5, 4, generator=torch.Generator().manual_seed(3))
    sample = sample_straight_through(logits, torch.Generator().manual_seed(4))
    assert sample.shape == (3, 5, 4)
    assert torch.equal(sample.detach().sum(-1), torch.ones(3, 5))
    assert torch.equal(sample.detach(), (sample.detach() == 1).float())  # exact zeros and ones
    (grad,) = torch.autograd.grad((sample * w).sum(), logits)
    (expected,) = torch.autograd.grad((torch.softmax(logits, -1) * w).sum(), logits)
    assert grad.abs().sum() > 0
    torch.testing.assert_close(grad, expected)


def test_straight_through_seeded_is_reproducible():
    logits = torch.zeros(64, 8, 8)
    first = sample_straight_through(logits, torch.Generator().manual_seed(7))
    second = sample_straight_through(logits, torch.Generator().manual_seed(7))
    other = sample_straight_through(logits, torch.Generator().manual_seed(8))
    assert torch.equal(first, second)
    assert not torch.equal(first, other)


def test_straight_through_frequencies_match_softmax():
    samples = 20000
    logits = torch.tensor([1.0, 0.0, -1.0, 2.0])
    sample = sample_straight_through(logits.expand(samples, 1, 4), torch.Generator().manual_seed(5))
    freq = sample.sum((0, 1)) / samples
    probs = torch.softmax(logits, -1)
    stderr = (probs * (1 - probs) / samples).sqrt()
    assert ((freq - probs).abs() < 4 * stderr).all(), (freq, probs)


# --- KL -------------------------------------------------------------------------------------

def test_categorical_kl_values():
    logits = torch.randn(2, 3, 4, 5)
    close(categorical_kl(logits, logits), torch.zeros(2, 3))
    lhs = torch.tensor([[[0.0, 0.0]]])  # p = [1/2, 1/2]
    rhs = torch.tensor([[[0.0, LN3]]])  # q = [1/4, 3/4]
    expected = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    close(categorical_kl(lhs, rhs), [expected])
    # Two groups: the second group has the reversed pair, KL(q || p).
    reverse = 0.25 * math.log(0.25 / 0.5) + 0.75 * math.log(0.75 / 0.5)
    close(categorical_kl(torch.tensor([[[0.0, 0.0], [0.0, LN3]]]),
                         torch.tensor([[[0.0, LN3], [0.0, 0.0]]])), [expected + reverse])


def kl_pair():
    """Two elements [B=2, S=1, C=2] with KL(post || prior) = KL(p || q) and KL(q || p)."""
    post = torch.tensor([[[0.0, 0.0]], [[0.0, LN3]]], requires_grad=True)
    prior = torch.tensor([[[0.0, LN3]], [[0.0, 0.0]]], requires_grad=True)
    kls = [0.5 * math.log(4 / 3), 0.25 * math.log(0.5) + 0.75 * math.log(1.5)]
    return post, prior, kls


def test_kl_balanced_values_and_gradient_split():
    post, prior, kls = kl_pair()
    loss, kl = kl_balanced(post, prior, balance=0.8, free=0.0)
    close(kl, kls)
    assert not kl.requires_grad
    close(loss, 0.8 * sum(kls) / 2 + 0.2 * sum(kls) / 2)
    post_grad, prior_grad = torch.autograd.grad(loss, (post, prior))
    # Explicit formula: prior only through the balance term, post only through the other.
    mean_kl = categorical_kl(post, prior).mean()
    post_full, prior_full = torch.autograd.grad(mean_kl, (post, prior))
    torch.testing.assert_close(prior_grad, 0.8 * prior_full)
    torch.testing.assert_close(post_grad, 0.2 * post_full)
    # Hand gradient of KL(p || softmax(z)) w.r.t. z is softmax(z) - p, over B = 2.
    p = torch.softmax(post.detach(), -1)
    q = torch.softmax(prior.detach(), -1)
    torch.testing.assert_close(prior_grad, 0.8 * (q - p) / 2)


def test_kl_balanced_free_nats_clip_the_average():
    post, prior, kls = kl_pair()
    assert max(kls) < 0.5
    loss, _ = kl_balanced(post, prior, balance=0.8, free=0.5)
    close(loss, 0.5)
    post_grad, prior_grad = torch.autograd.grad(loss, (post, prior))
    assert torch.equal(post_grad, torch.zeros_like(post))
    assert torch.equal(prior_grad, torch.zeros_like(prior))
    # Above the average but below one element: still clipped, because the mean is compared.
    loss, _ = kl_balanced(post, prior, free=(sum(kls) / 2 + max(kls)) / 2)
    assert torch.autograd.grad(loss, prior)[0].abs().sum() == 0


def test_kl_free_bits_free_bits_per_element_and_scales():
    # Element 0: KL(p || [0.01, 0.99]) > 1; element 1: KL(p || softmax([0, 0.1])) < 1.
    post = torch.zeros(2, 1, 2, requires_grad=True)
    prior = torch.tensor([[[0.0, math.log(99.0)]], [[0.0, 0.1]]], requires_grad=True)
    big = 0.5 * math.log(0.5 / 0.01) + 0.5 * math.log(0.5 / 0.99)
    loss, kl = kl_free_bits(post, prior, free=1.0, dyn_scale=0.5, rep_scale=0.1)
    assert kl[0] > 1 > kl[1]
    close(kl[0], big)
    close(loss, ((0.5 + 0.1) * big + (0.5 + 0.1) * 1.0) / 2)
    post_grad, prior_grad = torch.autograd.grad(loss, (post, prior))
    assert torch.equal(post_grad[1], torch.zeros(1, 2))
    assert torch.equal(prior_grad[1], torch.zeros(1, 2))
    post_full, prior_full = torch.autograd.grad(categorical_kl(post, prior)[0], (post, prior))
    torch.testing.assert_close(prior_grad[0], 0.5 * prior_full[0] / 2)
    torch.testing.assert_close(post_grad[0], 0.1 * post_full[0] / 2)
    assert post_grad[0].abs().sum() > 0
    # Scales select which side learns.
    loss, _ = kl_free_bits(post, prior, free=0.0, dyn_scale=1.0, rep_scale=0.0)
    post_grad, prior_grad = torch.autograd.grad(loss, (post, prior))
    assert post_grad.abs().sum() == 0 and prior_grad.abs().sum() > 0
    loss, _ = kl_free_bits(post, prior, free=0.0, dyn_scale=0.0, rep_scale=1.0)
    post_grad, prior_grad = torch.autograd.grad(loss, (post, prior))
    assert prior_grad.abs().sum() == 0 and post_grad.abs().sum() > 0


# --- lambda returns -------------------------------------------------------------------------

def column(*values):
    return torch.tensor(values, dtype=torch.float64).unsqueeze(-1)


def test_lambda_return_hand_example():
    reward = column(100.0, 1.0, 2.0, 3.0)  # index 0 unused
    cont = column(100.0, 0.9, 0.8, 0.7)  # index 0 unused
    value = column(5.0, 10.0, 20.0, 30.0)
    # R3 = 30; R2 = 3 + 0.7 * 30 = 24; R1 = 2 + 0.8 * (0.05 * 20 + 0.95 * 24) = 21.04;
    # R0 = 1 + 0.9 * (0.05 * 10 + 0.95 * 21.04) = 19.4392.
    returns = lambda_return(reward, cont, value, 0.95)
    close(returns, column(19.4392, 21.04, 24.0))


def random_rollout(seed, horizon=6, n=4):
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(horizon + 1, n, generator=gen, dtype=torch.float64) for _ in range(2)]


def test_lambda_return_zero_lambda_is_td():
    reward, value = random_rollout(0)
    cont = torch.full_like(reward, 0.97)
    expected = reward[1:] + cont[1:] * value[1:]
    torch.testing.assert_close(lambda_return(reward, cont, value, 0.0), expected)


def test_lambda_return_one_lambda_is_monte_carlo():
    reward, value = random_rollout(1)
    gamma, horizon = 0.9, reward.shape[0] - 1
    cont = torch.full_like(reward, gamma)
    returns = lambda_return(reward, cont, value, 1.0)
    for t in range(horizon):
        expected = sum(gamma ** (k - 1) * reward[t + k] for k in range(1, horizon - t + 1))
        expected = expected + gamma ** (horizon - t) * value[horizon]
        torch.testing.assert_close(returns[t], expected)


def test_lambda_return_terminal_cuts_bootstrap():
    reward, value = random_rollout(2)
    cont = torch.full_like(reward, 0.99)
    cont[2] = 0.0
    returns = lambda_return(reward, cont, value, 0.95)
    torch.testing.assert_close(returns[1], reward[2])
    torch.testing.assert_close(returns[0], reward[1] + 0.99 * (0.05 * value[1] + 0.95 * reward[2]))


# H = 2 by hand: reward, cont, value [3, 1]; lam 0.5, discount 0.9.
R, C, V = (torch.tensor([[1.0], [2.0], [3.0]]), torch.tensor([[0.9], [0.5], [0.8]]),
           torch.tensor([[10.0], [20.0], [30.0]]))


def test_imagined_targets_next_dreamerv3():
    returns, actor_target, weight = imagined_targets(R, C, V, 0.5, 0.9, "next")
    # R_1 = r_2 + c_2 v_2 = 27; R_0 = r_1 + c_1 (0.5 v_1 + 0.5 R_1) = 2 + 0.5 * 23.5
    torch.testing.assert_close(returns, torch.tensor([[13.75], [27.0]]))
    assert actor_target is returns
    torch.testing.assert_close(weight, torch.tensor([[1.0], [0.5], [0.4]]))  # c0..ct / 0.9


def test_imagined_targets_arrival_dreamerv2():
    """As danijar/dreamerv2's common.lambda_return(reward[:-1], value[:-1], disc[:-1],
    bootstrap=value[-1]): inputs = r_t + c_t v_t+1 (1 - lam), R_t = inputs_t + c_t lam R_t+1."""
    returns, actor_target, weight = imagined_targets(R, C, V, 0.5, 0.9, "arrival")
    # R_1 = r_1 + c_1 v_2 = 17; R_0 = r_0 + c_0 (0.5 v_1 + 0.5 R_1) = 1 + 0.9 * 18.5
    torch.testing.assert_close(returns, torch.tensor([[17.65], [17.0]]))
    torch.testing.assert_close(actor_target, torch.tensor([[17.0]]))  # R_t+1 for v_t, t < H-1
    torch.testing.assert_close(weight, torch.tensor([[1.0], [0.9], [0.45]]))  # 1, c0, c0 c1


def test_imagined_targets_terminal_start():
    """A terminal start (c_0 = 0): next weighs every step 0; arrival (DreamerV2) still trains
    step 0 (weight 1: v(s_0) learns the reward of arriving there) and nothing after it."""
    cont = C.clone()
    cont[0] = 0.0
    assert imagined_targets(R, cont, V, 0.5, 0.9, "next")[2].abs().sum() == 0
    torch.testing.assert_close(imagined_targets(R, cont, V, 0.5, 0.9, "arrival")[2],
                               torch.tensor([[1.0], [0.0], [0.0]]))


def test_lambda_return_shape_checks():
    x = torch.zeros(4, 3)
    with pytest.raises(AssertionError):
        lambda_return(x, torch.zeros(4, 2), x, 0.95)
    with pytest.raises(AssertionError):
        lambda_return(torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1, 3), 0.95)


# --- return normalisation and disagreement ---------------------------------------------------

def test_percentile_scale_first_call_ema_and_floor():
    returns = torch.arange(101.0, requires_grad=True)  # 5th / 95th percentiles are 5 and 95
    scale, low_high = percentile_scale(returns, None)
    close(low_high, [5.0, 95.0])
    close(scale, 90.0)
    assert not low_high.requires_grad and not scale.requires_grad
    close(percentile_scale(returns, torch.zeros(2))[1], [5.0, 95.0])  # zeros: none yet
    scale, low_high = percentile_scale(returns, torch.tensor([0.0, 10.0]), decay=0.99)
    close(low_high, [0.01 * 5.0, 0.99 * 10.0 + 0.01 * 95.0])
    close(scale, 10.85 - 0.05)
    scale, low_high = percentile_scale(returns.detach() * 0.001, None)
    close(low_high, [0.005, 0.095])
    close(scale, 1.0)


def test_disagreement():
    same = torch.randn(1, 3, 5, 4).expand(6, 3, 5, 4)
    close(disagreement(same), torch.zeros(3, 5))
    predictions = torch.tensor([[[0.0, 1.0, 3.0]], [[2.0, 5.0, 3.0]]])  # [K=2, B=1, D=3]
    close(disagreement(predictions), [(1.0 + 2.0 + 0.0) / 3])
    three = torch.tensor([[0.0], [3.0], [6.0]]).unsqueeze(1)  # [K=3, 1, D=1], var = 6
    close(disagreement(three), [math.sqrt(6.0)])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")
def test_cuda_smoke():
    bins = twohot_bins(device="cuda")
    y = torch.randn(8, device="cuda")
    close(twohot_mean(torch.log(twohot(y, bins)), bins).cpu(), y.cpu(), rtol=0, atol=1e-4)
    logits = torch.randn(8, 4, 5, device="cuda", requires_grad=True)
    sample = sample_straight_through(logits, torch.Generator("cuda").manual_seed(0))
    loss, _ = kl_free_bits(sample, logits)
    loss.backward()
    scale, low_high = percentile_scale(torch.randn(100, device="cuda"), None)
    assert scale.device.type == low_high.device.type == "cuda"


def test_kl_losses_average_only_where_the_mask_is_set():
    torch.manual_seed(0)
    post, prior = torch.randn(2, 3, 4, 5), torch.randn(2, 3, 4, 5)
    mask = torch.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    keep = mask.bool()
    for fn in (lambda p, q, m=None: kl_balanced(p, q, 0.8, 0.0, mask=m),
               lambda p, q, m=None: kl_free_bits(p, q, 0.5, 0.5, 0.1, mask=m)):
        masked, _ = fn(post, prior, mask)
        selected, _ = fn(post[keep].unsqueeze(0), prior[keep].unsqueeze(0))
        torch.testing.assert_close(masked, selected)
