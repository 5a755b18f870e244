"""The Dreamer learner's model code (nets, RSSM, world model, behaviour, agent) on tiny sizes.

Data layout (learner/rssm.py): action[t] led to obs[t] (zeros at is_first), reward[t] is for
arriving at obs[t]. Everything runs on the CPU with the `tiny` preset and small batches.

Several tests make the posterior sampling deterministic by scaling the last layer of the
RSSM's posterior net by a large factor: the posterior logits then differ by thousands between
classes, softmax is exactly one-hot in float32 and `multinomial` can only pick the argmax.
That lets two runs that consume the global RNG in a different order be compared exactly.
"""

import math

import pytest
import torch
from torch.nn import functional as F

from learner.agent import Agent
from learner.behavior import ActorCritic, Plan2Explore
from learner.config import load
from learner.maths import disagreement, percentile_scale
from learner.nets import GATHER_MIN_ROWS, obs_kind
from learner.rssm import RSSM
from learner.world_model import BATCH_FIELDS, WorldModel

A = 4  # action dim
OBS = {"image": ((64, 64, 3), "uint8"), "grid": ((7, 7, 3), "uint8"), "vector": ((5,), "float32")}
ALGOS = ("dreamerv2", "dreamerv3")


def config(*presets: str, overrides=()):
    """`presets` after the algo and `tiny` (so tiny's sizes win over the algo's lengths)."""
    names = list(presets)
    algo = [p for p in names if p in ALGOS] or ["dreamerv2"]
    rest = [p for p in names if p not in ALGOS]
    return load([*algo, "tiny", *rest], ["behavior.horizon=5", *overrides])


def make_obs(kind: str, lead: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    shape, _ = OBS[kind]
    if kind == "image":
        return torch.randint(0, 256, (*lead, *shape), generator=gen, dtype=torch.uint8)
    if kind == "grid":
        return torch.randint(0, 11, (*lead, *shape), generator=gen, dtype=torch.uint8)
    return 3 * torch.randn(*lead, *shape, generator=gen)


def make_batch(kind: str = "vector", b: int = 2, t: int = 8, seed: int = 0) -> dict:
    """Row 0: one episode, its last two steps padding. Row 1: an episode ends (terminal) at
    step 3 and a new one starts at step 4."""
    gen = torch.Generator().manual_seed(seed)
    action = F.one_hot(torch.randint(0, A, (b, t), generator=gen), A).float()
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    is_terminal = torch.zeros(b, t, dtype=torch.bool)
    valid = torch.ones(b, t, dtype=torch.bool)
    valid[0, -2:] = False
    if b > 1 and t > 4:
        is_terminal[1, 3] = True
        is_first[1, 4] = True
    action[is_first] = 0.0
    return {"obs": make_obs(kind, (b, t), gen), "action": action,
            "reward": torch.randn(b, t, generator=gen), "is_first": is_first,
            "is_terminal": is_terminal, "valid": valid}


def make_agent(kind: str = "vector", *presets: str, overrides=(), seed: int = 0) -> Agent:
    torch.manual_seed(seed)
    shape, dtype = OBS[kind]
    return Agent(shape, dtype, A, config(*presets, overrides=overrides))


def sharpen_posterior(rssm: RSSM, factor: float = 1e7) -> None:
    with torch.no_grad():
        last = rssm.obs_post[-1]
        last.weight.mul_(factor)
        last.bias.mul_(factor)


def make_rssm(seed: int = 0, embed_dim: int = 16, sharp: bool = False, algo: str = "dreamerv2"):
    torch.manual_seed(seed)
    rssm = RSSM(A, embed_dim, config(algo).model)
    if sharp:
        sharpen_posterior(rssm)
    return rssm


def assert_finite_scalars(metrics: dict) -> None:
    bad = {k: v for k, v in metrics.items() if not math.isfinite(float(torch.as_tensor(v).detach()))}
    assert not bad, bad


WM_KEYS = {"recon_loss", "reward_loss", "kl_loss", "kl", "post_entropy", "prior_entropy",
           "world_model_loss", "world_model_grad_norm"}


def behaviour_keys(name: str) -> set[str]:
    return {f"{name}_{k}" for k in ("imagined_return", "imagined_reward", "actor_entropy",
                                    "advantage", "actor_loss", "critic_loss",
                                    "actor_grad_norm", "critic_grad_norm")}


# --- 1. shapes and training steps for every preset and observation kind --------------------

@pytest.mark.parametrize("kind", sorted(OBS))
@pytest.mark.parametrize("algo", ALGOS)
def test_world_model_loss_and_train_step(algo, kind):
    agent = make_agent(kind, algo)
    cfg = agent.config
    batch = make_batch(kind, b=2, t=8)
    loss, metrics, post = agent.world_model.loss(batch)
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert_finite_scalars(metrics)
    s, c = cfg.model.stoch, cfg.model.classes
    assert post["deter"].shape == (2, 8, cfg.model.deter)
    assert post["stoch"].shape == (2, 8, s, c)
    assert post["logits"].shape == (2, 8, s, c)
    assert torch.equal(post["stoch"].sum(-1), torch.ones(2, 8, s))  # one-hot samples
    assert agent.world_model.cont_head is not None

    before = [p.detach().clone() for p in agent.world_model.parameters()]
    out = agent.update(batch)
    assert WM_KEYS | {"cont_loss"} | behaviour_keys("task") <= set(out), sorted(out)
    assert not any(k.startswith(("explore_", "ensemble_")) for k in out), sorted(out)
    assert_finite_scalars(out)
    assert all(isinstance(v, float) for v in out.values())
    assert out["world_model_grad_norm"] > 0 and out["task_actor_grad_norm"] > 0
    changed = [not torch.equal(b, p) for b, p in zip(before, agent.world_model.parameters())]
    assert sum(changed) > len(changed) // 2  # the optimiser stepped
    assert int(agent.updates) == 1


@pytest.mark.parametrize("separate", [False, True])
def test_plan2explore_train_step(separate):
    agent = make_agent("grid", "dreamerv3", "p2e",
                       overrides=[f"plan2explore.separate_policies={str(separate).lower()}"])
    assert agent.explore is not None
    assert (agent.explore_behavior is not None) == separate
    assert agent.acting_behavior() is (agent.explore_behavior if separate else agent.task_behavior)
    expected_opts = {"world_model", "task_actor", "task_critic", "ensemble"}
    if separate:
        expected_opts |= {"explore_actor", "explore_critic"}
    assert set(agent.optimizers) == expected_opts
    out = agent.update(make_batch("grid"))
    expected = WM_KEYS | {"ensemble_loss", "ensemble_grad_norm"} | behaviour_keys("task")
    if separate:
        expected |= behaviour_keys("explore")
    assert expected <= set(out), sorted(expected - set(out))
    assert "cont_loss" not in out  # p2e is recon_only
    assert_finite_scalars(out)
    assert out["ensemble_grad_norm"] > 0
    if separate:  # the exploring policy is trained on a (positive) intrinsic reward
        assert out["explore_imagined_reward"] > 0


def _grads(loss, params):
    return torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)


def _nonzero(grads) -> bool:
    return any(g is not None and bool(g.abs().sum() > 0) for g in grads)


@pytest.mark.parametrize("algo", ALGOS)
def test_recon_only_reward_loss_does_not_shape_the_representation(algo):
    torch.manual_seed(0)
    shape, dtype = OBS["vector"]
    wm = WorldModel(shape, dtype, A, config(algo, "p2e"))
    assert wm.cont_head is None
    _, metrics, post = wm.loss(make_batch())
    assert "cont_loss" not in metrics
    torch.testing.assert_close(wm.cont(wm.rssm.feat(post)), torch.ones(2, 8))
    rep = list(wm.encoder.parameters()) + list(wm.rssm.parameters())
    grads = _grads(metrics["reward_loss"], rep)
    assert not _nonzero(grads), "reward loss sends gradients into the encoder/RSSM"
    # Not vacuous: the decoder loss does reach the encoder, and the reward head does learn.
    assert _nonzero(_grads(metrics["recon_loss"], list(wm.encoder.parameters())))
    assert _nonzero(_grads(metrics["reward_loss"], list(wm.reward_head.parameters())))


def test_without_recon_only_reward_loss_shapes_the_representation():
    # dreamerv2: the reward head is not zero-initialised, so gradients reach the encoder.
    torch.manual_seed(0)
    shape, dtype = OBS["vector"]
    wm = WorldModel(shape, dtype, A, config("dreamerv2"))
    _, metrics, _ = wm.loss(make_batch())
    assert _nonzero(_grads(metrics["reward_loss"], list(wm.encoder.parameters())))


@pytest.mark.parametrize("algo", ALGOS)
def test_deter_heads_predict_a_step_without_its_observation(algo):
    """head_inputs=deter: the reward and continue of arriving at obs[t] come from deter[t],
    which the prior has before obs[t]; changing the last frame changes neither. With the
    authors' deter_stoch it changes both (the posterior's stoch sees the frame)."""
    shape, dtype = OBS["vector"]
    batch = make_batch(b=1, t=6)
    changed = {**batch, "obs": batch["obs"].clone()}
    changed["obs"][:, -1] = 0.0  # NLE's blank end-of-game frame
    for inputs, same in (("deter", True), ("deter_stoch", False)):
        torch.manual_seed(0)
        wm = WorldModel(shape, dtype, A, config(algo, overrides=[f"world_model.head_inputs={inputs}"]))
        with torch.no_grad():
            wm.reward_head.net[-1].weight.normal_()  # dreamerv3 zero-initialises it
            outputs = []
            for b in (batch, changed):
                torch.manual_seed(1)  # the same posterior samples
                _, _, post = wm.loss(b)
                feat = wm.rssm.feat(post)
                outputs.append((wm.reward(feat), wm.cont(feat)))
        (reward, cont), (reward2, cont2) = outputs
        torch.testing.assert_close(reward[:, :-1], reward2[:, :-1])
        assert torch.equal(reward[:, -1], reward2[:, -1]) is same, inputs
        assert torch.equal(cont[:, -1], cont2[:, -1]) is same, inputs


def test_deter_heads_take_imagined_one_hot_features_and_train():
    agent = make_agent("grid", "dreamerv3", overrides=["world_model.head_inputs=deter"])
    wm = agent.world_model
    with torch.no_grad():
        wm.reward_head.net[-1].weight.normal_()  # zero-initialised: any input would give 0
    gen = torch.Generator().manual_seed(0)
    state = wm.rssm.initial(GATHER_MIN_ROWS)  # enough rows for OneHotFeat's gathers
    state["deter"] = torch.randn(state["deter"].shape, generator=gen)
    state["stoch"] = F.one_hot(torch.randint(0, state["stoch"].shape[-1], state["stoch"].shape[:-1],
                                             generator=gen), state["stoch"].shape[-1]).float()
    onehot, dense = wm.rssm.onehot_feat(state), wm.rssm.feat(state)
    assert wm.reward(dense).std() > 0
    torch.testing.assert_close(wm.reward(onehot), wm.reward(dense))
    torch.testing.assert_close(wm.cont(onehot), wm.cont(dense))
    out = agent.update(make_batch("grid"))
    assert_finite_scalars(out)
    assert out["reward_loss"] > 0 and out["task_actor_grad_norm"] > 0


# --- 2. observation kinds ------------------------------------------------------------------

@pytest.mark.parametrize("shape,dtype,kind", [
    ((64, 64, 3), "uint8", "image"), ((32, 48, 1), "uint8", "image"),
    ((7, 7, 3), "uint8", "grid"), ((9, 9), "int64", "grid"), ((5,), "int32", "grid"),
    ((5,), "float32", "vector"), ((17,), "float64", "vector"),
])
def test_obs_kind(shape, dtype, kind):
    assert obs_kind(shape, dtype) == kind


@pytest.mark.parametrize("shape,dtype", [((3, 4), "float32"), ((64, 64, 3), "float32"),
                                         ((5,), "complex64")])
def test_obs_kind_rejects_unsupported(shape, dtype):
    with pytest.raises(ValueError, match="obs") as info:
        obs_kind(shape, dtype)
    assert dtype in str(info.value) and str(list(shape)) in str(info.value)
    with pytest.raises(ValueError):
        Agent(shape, dtype, A, config())


# --- 3. batch checks -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def vector_wm():
    torch.manual_seed(0)
    shape, dtype = OBS["vector"]
    return WorldModel(shape, dtype, A, config())


@pytest.mark.parametrize("field", BATCH_FIELDS)
def test_check_batch_missing_field(vector_wm, field):
    batch = make_batch()
    del batch[field]
    with pytest.raises(ValueError, match=field):
        vector_wm.check_batch(batch)
    with pytest.raises(ValueError, match=field):
        vector_wm.loss(batch)


@pytest.mark.parametrize("field,shape", [
    ("obs", (2, 8, 6)), ("obs", (2, 8)), ("action", (2, 8, A + 1)), ("action", (2, 8)),
    ("is_first", (2, 9)), ("is_terminal", (2, 8, 1)), ("reward", (2, 8, 1)),
    ("reward", (2,)),        # 1-D reward: B and T cannot even be read from it
    ("valid", (2, 8, 1)),    # otherwise an opaque RuntimeError deep in masked_mean
    ("valid", (2, 1)),       # otherwise broadcasts silently: world-model losses x T
])
def test_check_batch_wrong_shape(vector_wm, field, shape):
    batch = make_batch()
    batch[field] = torch.zeros(shape, dtype=batch[field].dtype)
    with pytest.raises(ValueError, match=f"'{field}'"):
        vector_wm.check_batch(batch)


def test_check_batch_accepts_good_batch_without_valid(vector_wm):
    batch = make_batch()
    vector_wm.check_batch(batch)
    del batch["valid"]
    vector_wm.check_batch(batch)
    loss, _, _ = vector_wm.loss(batch)
    assert torch.isfinite(loss)


# --- 4. is_first resets the recurrent state ------------------------------------------------

def _seq(b=2, t=10, embed_dim=16, seed=0):
    gen = torch.Generator().manual_seed(seed)
    embed = torch.randn(b, t, embed_dim, generator=gen)
    action = F.one_hot(torch.randint(0, A, (b, t), generator=gen), A).float()
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    action[:, 0] = 0
    return embed, action, is_first


def test_reset_step_depends_on_nothing_before_it():
    rssm = make_rssm()
    embed, action, is_first = _seq()
    r = 4
    is_first[:, r] = True
    with torch.no_grad():
        torch.manual_seed(1)
        post1, prior1 = rssm.observe(embed, action, is_first)
        embed2, action2 = embed.clone(), action.clone()
        embed2[:, :r] = torch.randn_like(embed2[:, :r])
        action2[:, :r + 1] = action2[:, :r + 1].roll(1, -1)  # also the (ignored) reset action
        torch.manual_seed(2)
        post2, prior2 = rssm.observe(embed2, action2, is_first)
    assert not torch.allclose(post1["deter"][:, r - 1], post2["deter"][:, r - 1])
    torch.testing.assert_close(post1["deter"][:, r], post2["deter"][:, r], rtol=0, atol=0)
    torch.testing.assert_close(post1["logits"][:, r], post2["logits"][:, r], rtol=0, atol=0)
    torch.testing.assert_close(prior1["logits"][:, r], prior2["logits"][:, r], rtol=0, atol=0)


def test_is_first_mid_sequence_equals_observing_the_suffix_alone():
    rssm = make_rssm(sharp=True)
    embed, action, is_first = _seq()
    r = 4
    is_first[:, r] = True
    with torch.no_grad():
        torch.manual_seed(1)
        full, _ = rssm.observe(embed, action, is_first)
        torch.manual_seed(2)
        suffix, _ = rssm.observe(embed[:, r:], action[:, r:], is_first[:, r:])
        no_reset = is_first.clone()
        no_reset[:, r] = False
        torch.manual_seed(1)
        carried, _ = rssm.observe(embed, action, no_reset)
    assert bool((full["logits"].softmax(-1).amax(-1) == 1).all())  # deterministic posteriors
    for key in ("deter", "stoch", "logits"):
        torch.testing.assert_close(full[key][:, r:], suffix[key], rtol=1e-5, atol=1e-6)
    # Not vacuous: without the reset the state carries over.
    assert not torch.allclose(carried["deter"][:, r], full["deter"][:, r], atol=1e-3)


# --- 5. action alignment -------------------------------------------------------------------

def test_prior_at_t_uses_action_t_not_action_t_plus_1():
    rssm = make_rssm()
    embed, action, is_first = _seq()
    t = 3

    def run(act, first=is_first):
        torch.manual_seed(5)
        with torch.no_grad():
            post, prior = rssm.observe(embed, act, first)
        return post, prior

    base, base_prior = run(action)
    later = action.clone()
    later[:, t + 1] = later[:, t + 1].roll(1, -1)
    post, prior = run(later)
    torch.testing.assert_close(post["deter"][:, :t + 1], base["deter"][:, :t + 1], rtol=0, atol=0)
    torch.testing.assert_close(prior["logits"][:, :t + 1], base_prior["logits"][:, :t + 1],
                               rtol=0, atol=0)
    assert (post["deter"][:, t + 1] - base["deter"][:, t + 1]).abs().amax(-1).min() > 1e-4

    now = action.clone()
    now[:, t] = now[:, t].roll(1, -1)
    post, prior = run(now)
    torch.testing.assert_close(post["deter"][:, :t], base["deter"][:, :t], rtol=0, atol=0)
    assert (post["deter"][:, t] - base["deter"][:, t]).abs().amax(-1).min() > 1e-4
    assert (prior["logits"][:, t] - base_prior["logits"][:, t]).abs().amax((-2, -1)).min() > 1e-4


def test_action_at_is_first_step_is_ignored():
    rssm = make_rssm()
    embed, action, is_first = _seq()
    is_first[:, 5] = True
    perturbed = action.clone()
    perturbed[:, 0] = torch.eye(A)[1]
    perturbed[:, 5] = 5 * torch.ones(A)
    outs = []
    for act in (action, perturbed):
        torch.manual_seed(5)
        with torch.no_grad():
            outs.append(rssm.observe(embed, act, is_first))
    for a, b in zip(*outs):  # posteriors carry deter/stoch/logits, priors deter/logits
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


# --- 6. imagination ------------------------------------------------------------------------

def test_imagine_layout():
    rssm = make_rssm()
    embed, action, is_first = _seq(b=2, t=3)
    with torch.no_grad():
        post, _ = rssm.observe(embed, action, is_first)
    start = {k: v.flatten(0, 1) for k, v in post.items()}
    n, horizon = 6, 5
    gen = torch.Generator().manual_seed(0)
    policy = lambda feat: F.one_hot(torch.randint(0, A, feat.shape[:1], generator=gen), A).float()
    with torch.no_grad():
        states, actions = rssm.imagine(policy, start, horizon)
    assert states["deter"].shape == (horizon + 1, n, rssm.deter)
    assert states["stoch"].shape == (horizon + 1, n, rssm.stoch, rssm.classes)
    assert states["logits"].shape == (horizon + 1, n, rssm.stoch, rssm.classes)
    for key in ("deter", "stoch", "logits"):
        assert torch.equal(states[key][0], start[key])
    assert actions.shape == (horizon + 1, n, A)
    assert torch.equal(actions[:-1].sum(-1), torch.ones(horizon, n))
    assert set(actions[:-1].unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(actions[-1], torch.zeros(n, A))
    # action[t] is taken in state t: state t+1's deter comes from (state t, action t).
    with torch.no_grad():
        for t in range(horizon):
            step = rssm.img_step({k: states[k][t] for k in states},
                                 rssm.img_in_action(actions[t]))
            torch.testing.assert_close(step["deter"], states["deter"][t + 1])
            torch.testing.assert_close(step["logits"], states["logits"][t + 1])


# --- 7. actor-critic -----------------------------------------------------------------------

def imagination_setup(algo, **batch):
    """(world model, task actor-critic, start states [N, ...], N) from one batch's posteriors
    (`batch`: make_batch's sizes)."""
    agent = make_agent("vector", algo)
    with torch.no_grad():
        _, _, post = agent.world_model.loss(make_batch(**batch))
    start = {k: v.flatten(0, 1) for k, v in post.items()}
    return agent.world_model, agent.task_behavior, start, start["deter"].shape[0]


@pytest.mark.parametrize("algo", ALGOS)
def test_actor_critic_zero_reward(algo):
    wm, ac, start, n = imagination_setup(algo)
    zero = lambda feat, actions: torch.zeros(feat.shape[:2])
    actor_loss, critic_loss, metrics = ac.loss(wm, start, torch.ones(n), zero)
    assert actor_loss.dim() == 0 and critic_loss.dim() == 0
    assert torch.isfinite(actor_loss) and torch.isfinite(critic_loss)
    assert_finite_scalars(metrics)
    assert metrics["imagined_reward"] == 0
    if algo == "dreamerv3":  # zero-initialised critic head: value 0, so returns are 0
        assert abs(float(metrics["imagined_return"])) < 1e-4
        assert abs(float(metrics["advantage"])) < 1e-4
    # Imagination carries no gradient into the world model.
    (actor_loss + critic_loss).backward()
    assert all(p.grad is None for p in wm.parameters())
    assert _nonzero([p.grad for p in ac.actor.parameters()])
    assert all(p.grad is None for p in ac.slow_critic.parameters())


def test_imagination_from_terminal_start_states_is_not_trained_on():
    """returns=next (DreamerV3); DreamerV2's arrival weights are in test_learner_maths."""
    wm, ac, start, n = imagination_setup("dreamerv3")
    one = lambda feat, actions: torch.ones(feat.shape[:2])
    actor_loss, critic_loss, _ = ac.loss(wm, start, torch.zeros(n), one)
    assert actor_loss == 0 and critic_loss == 0
    actor_loss, critic_loss, _ = ac.loss(wm, start, torch.ones(n), one)
    assert actor_loss != 0 and critic_loss != 0


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def _perturb(module, seed):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=gen))


def _equal(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b))


def _ac_losses(ac, wm, start, n, seed=0):
    torch.manual_seed(seed)  # the same imagined actions each call
    reward = lambda feat, actions: feat.deter[:, :, 0].sin()
    actor_loss, critic_loss, metrics = ac.loss(wm, start, torch.ones(n), reward)
    return float(actor_loss.detach()), float(critic_loss.detach()), float(metrics["imagined_return"])


@pytest.mark.parametrize("algo,target", [("dreamerv2", "slow"), ("dreamerv3", "fast")])
def test_returns_and_baselines_come_from_the_configured_critic(algo, target):
    """DreamerV3 (slowtar False): returns and baselines from the fast critic, the slow one
    only in the regulariser; DreamerV2: from the target (slow) critic."""
    wm, ac, start, n = imagination_setup(algo)
    assert ac.cfg.critic_target == target
    _perturb(ac.critic, 1)
    _perturb(ac.slow_critic, 2)
    base = _ac_losses(ac, wm, start, n)
    other = ac.slow_critic if target == "fast" else ac.critic
    _perturb(other, 3)
    changed = _ac_losses(ac, wm, start, n)
    assert changed[0] == base[0] and changed[2] == base[2]  # actor loss, returns: untouched
    # The critic loss: through the slow regulariser (dreamerv3), or the fast critic itself.
    assert changed[1] != base[1]


def test_dreamerv3_critic_loss_adds_the_slow_regulariser():
    """critic loss = weight x (loss(returns) + slowreg x loss(sg(slow prediction))), as
    DreamerV3's VFunction.loss with critic_slowreg logprob and slowreg 1."""
    wm, ac, start, n = imagination_setup("dreamerv3")
    _perturb(ac.slow_critic, 2)
    assert ac.cfg.slowreg == 1.0
    with_reg = _ac_losses(ac, wm, start, n)[1]
    ac.cfg = ac.cfg.__class__({**ac.cfg.to_dict(), "slowreg": 0.0})
    without = _ac_losses(ac, wm, start, n)[1]
    torch.manual_seed(0)
    feat = wm.rssm.feat(wm.rssm.imagine(ac.act, start, ac.cfg.horizon)[0])
    cont = ac.cfg.discount * wm.cont(feat)
    cont[0] = ac.cfg.discount
    weight = (torch.cumprod(cont, 0) / ac.cfg.discount)[:-1]
    reg = float((weight * ac.critic.loss(feat[:-1], ac.slow_critic(feat[:-1]))).mean().detach())
    assert with_reg == pytest.approx(without + reg, rel=1e-5)


def test_slow_critic_hard_copy_every_n_updates_dreamerv2():
    torch.manual_seed(0)
    cfg = config("dreamerv2", overrides=["behavior.slow_critic_every=3"])
    assert cfg.behavior.slow_critic_mix == 1.0
    ac = ActorCritic(64, A, cfg)
    assert _equal(_params(ac.slow_critic), _params(ac.critic))
    initial = _params(ac.slow_critic)
    for round_ in range(2):
        _perturb(ac.critic, round_)
        for _ in range(2):
            ac.update_slow_critic()
            assert _equal(_params(ac.slow_critic), initial)
        ac.update_slow_critic()
        assert _equal(_params(ac.slow_critic), _params(ac.critic))  # exact copy
        initial = _params(ac.slow_critic)


def test_slow_critic_ema_dreamerv3():
    torch.manual_seed(0)
    cfg = config("dreamerv3")
    assert cfg.behavior.slow_critic_every == 1
    mix = cfg.behavior.slow_critic_mix
    ac = ActorCritic(64, A, cfg)
    _perturb(ac.critic, 0)
    slow = _params(ac.slow_critic)
    fast = _params(ac.critic)
    for _ in range(2):
        ac.update_slow_critic()
        slow = [s + mix * (f - s) for s, f in zip(slow, fast)]
        for got, want in zip(_params(ac.slow_critic), slow):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-7)
    assert not _equal(_params(ac.slow_critic), fast)


def test_agent_train_updates_slow_critic_on_schedule():
    agent = make_agent("vector", "dreamerv2", overrides=["behavior.slow_critic_every=2"])
    ac = agent.task_behavior
    initial = _params(ac.slow_critic)
    batch = make_batch()
    agent.update(batch)
    assert _equal(_params(ac.slow_critic), initial)
    assert not _equal(_params(ac.critic), initial)
    agent.update(batch)
    assert _equal(_params(ac.slow_critic), _params(ac.critic))


# --- 8. Plan2Explore -----------------------------------------------------------------------

def test_plan2explore_disagreement_lower_on_training_transitions():
    torch.manual_seed(0)
    cfg = config("dreamerv2", "p2e", overrides=["model.deter=32", "model.units=64",
                                                "model.stoch=8", "model.classes=8"])
    rssm = RSSM(A, 16, cfg.model)
    s, c = cfg.model.stoch, cfg.model.classes
    p2e = Plan2Explore(rssm.feat_dim, A, s * c, cfg)
    b, t = 2, 8
    gen = torch.Generator().manual_seed(1)

    def posts(gen):
        stoch = F.one_hot(torch.randint(0, c, (b, t, s), generator=gen), c).float()
        return {"deter": torch.randn(b, t, cfg.model.deter, generator=gen).tanh(),
                "stoch": stoch, "logits": torch.zeros(b, t, s, c)}

    post = posts(gen)
    action = F.one_hot(torch.randint(0, A, (b, t), generator=gen), A).float()
    mask = torch.ones(b, t)
    opt = torch.optim.Adam(p2e.parameters(), lr=1e-3)
    first = None
    for _ in range(200):
        loss = p2e.loss(post, action, mask, RSSM.feat)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first
    with torch.no_grad():
        feat = RSSM.feat(post)
        seen = disagreement(p2e(feat[:, :-1], action[:, 1:])).mean()
        other = posts(torch.Generator().manual_seed(2))
        other_action = F.one_hot(torch.randint(0, A, (b, t), generator=gen), A).float()
        unseen = disagreement(p2e(RSSM.feat(other)[:, :-1], other_action[:, 1:])).mean()
        # intrinsic(): [H+1, N], 0 for the start state
        reward = p2e.intrinsic(feat.transpose(0, 1), action.transpose(0, 1))
    assert seen < 0.5 * unseen, (float(seen), float(unseen))
    assert reward.shape == (t, b) and torch.equal(reward[0], torch.zeros(b))
    assert bool((reward[1:] > 0).all())


# --- 9. L2 baseline ------------------------------------------------------------------------
# Tested through agent._l2 (the exact penalty per parameter group), plus one check through
# the train metrics that the penalty is really part of the optimised world-model loss.

L2_PREFIXES = ("world_model.", "task_behavior.actor.", "task_behavior.critic.")


def test_l2_penalty_after_task_boundary():
    agent = make_agent("vector", overrides=["l2.enabled=true", "l2.lam=0.5"])
    batch = make_batch()
    agent.update(batch)
    for prefix in L2_PREFIXES:
        assert float(agent._l2(prefix).detach()) == 0  # no anchor yet
    agent.task_boundary()
    for prefix in L2_PREFIXES:
        assert float(agent._l2(prefix).detach()) == 0  # weights equal the anchor
    agent.update(batch)
    for prefix in L2_PREFIXES:
        penalty = agent._l2(prefix).detach()
        expected = 0.5 * sum(float((p.detach() - agent.anchor[k]).pow(2).sum())
                             for k, p in agent.named_parameters() if k.startswith(prefix))
        assert float(penalty) > 0
        assert math.isclose(float(penalty), expected, rel_tol=1e-4)
    # The penalty (before the step) is in the world-model loss that is optimised.
    expected = float(agent._l2("world_model.").detach())
    out = agent.update(batch)
    parts = out["recon_loss"] + out["reward_loss"] + out["cont_loss"] + out["kl_loss"]
    assert math.isclose(out["world_model_loss"] - parts, expected, rel_tol=1e-3, abs_tol=1e-6)


def test_l2_disabled_stays_zero():
    agent = make_agent("vector")
    agent.task_boundary()
    assert agent.anchor is None
    agent.update(make_batch())
    for prefix in L2_PREFIXES:
        assert float(agent._l2(prefix).detach()) == 0
    out = agent.update(make_batch())
    parts = out["recon_loss"] + out["reward_loss"] + out["cont_loss"] + out["kl_loss"]
    assert math.isclose(out["world_model_loss"], parts, rel_tol=1e-5)


# --- 10. checkpoint round trip -------------------------------------------------------------

def _policy_actions(agent, kind, steps=4, n=3, seed=11):
    policy = agent.policy()
    gen = torch.Generator().manual_seed(3)
    torch.manual_seed(seed)
    state = policy.initial(n)
    actions = []
    for t in range(steps):
        is_first = torch.full((n,), t == 0)
        state, action = policy(state, make_obs(kind, (n,), gen), is_first)
        actions.append(action)
    return torch.stack(actions)


@pytest.mark.parametrize("kind,presets,overrides", [
    ("vector", ("dreamerv3",), ()),
    ("grid", ("dreamerv2", "p2e"), ("plan2explore.separate_policies=true",)),
])
def test_checkpoint_round_trip(tmp_path, kind, presets, overrides):
    agent = make_agent(kind, *presets, overrides=overrides, seed=0)
    batch = make_batch(kind)
    torch.manual_seed(1)
    agent.update(make_batch(kind, seed=1))  # optimiser moments, return range, counters
    path = tmp_path / "ckpt.pt"
    torch.save({"agent": agent.state_dict(),
                "optimizers": {k: o.state_dict() for k, o in agent.optimizers.items()}}, path)

    fresh = make_agent(kind, *presets, overrides=overrides, seed=99)
    assert not torch.equal(next(fresh.parameters()), next(agent.parameters()))
    state = torch.load(path)
    fresh.load_state_dict(state["agent"])
    assert set(state["optimizers"]) == set(fresh.optimizers)
    for name, opt in fresh.optimizers.items():
        opt.load_state_dict(state["optimizers"][name])
    assert int(fresh.updates) == 1

    assert torch.equal(_policy_actions(agent, kind), _policy_actions(fresh, kind))
    results = []
    for a in (agent, fresh):
        torch.manual_seed(7)
        results.append(a.update(batch))
    assert results[0] == results[1]
    for p, q in zip(agent.parameters(), fresh.parameters()):
        assert torch.equal(p, q)
    assert torch.equal(_policy_actions(agent, kind), _policy_actions(fresh, kind))


# --- 11. the acting policy -----------------------------------------------------------------

@pytest.mark.parametrize("kind", ["image", "vector"])
def test_policy_actions_and_reset(kind):
    agent = make_agent(kind, "dreamerv3")
    policy = agent.policy()
    ac = agent.acting_behavior()
    n = 3
    gen = torch.Generator().manual_seed(0)
    state = policy.initial(n)
    for t in range(3):
        obs = make_obs(kind, (n,), gen)
        state, action = policy(state, obs, torch.full((n,), t == 0))
        assert action.shape == (n, A)
        assert torch.equal(action.sum(-1), torch.ones(n))
        assert set(action.unique().tolist()) <= {0.0, 1.0}
        assert not action.requires_grad and torch.is_inference(action)
        assert all(not v.requires_grad for v in state[0].values())
        assert torch.equal(state[1], action)  # the previous action is carried in the state
    assert not any(p.grad is not None for p in agent.parameters())

    obs = make_obs(kind, (n,), gen)
    # A full reset equals a fresh initial state: same latent, same action for the same seed.
    torch.manual_seed(4)
    (post_reset, _), a_reset = policy(state, obs, torch.ones(n, dtype=torch.bool))
    torch.manual_seed(4)
    (post_fresh, _), a_fresh = policy(policy.initial(n), obs, torch.ones(n, dtype=torch.bool))
    for key in ("deter", "stoch", "logits"):
        assert torch.equal(post_reset[key], post_fresh[key]), key
    assert torch.equal(a_reset, a_fresh)

    # A partial reset: under the same seed the reset rows draw the same samples as the fresh
    # state's rows (multinomial uses a fixed number of draws per row), so their latent, actor
    # logits and actions match; the row that was not reset keeps its history.
    is_first = torch.tensor([True, False, True])
    torch.manual_seed(4)
    (post_mixed, _), a_mixed = policy(state, obs, is_first)
    with torch.no_grad():
        logits_mixed = ac.logits(agent.world_model.rssm.feat(post_mixed))
        logits_fresh = ac.logits(agent.world_model.rssm.feat(post_fresh))
    for key in ("deter", "stoch", "logits"):
        assert torch.equal(post_mixed[key][is_first], post_fresh[key][is_first]), key
    assert torch.equal(logits_mixed[is_first], logits_fresh[is_first])
    assert torch.equal(a_mixed[is_first], a_fresh[is_first])
    assert not torch.allclose(post_mixed["deter"][1], post_fresh["deter"][1], atol=1e-4)


def test_policy_agrees_with_observe_on_the_replay_layout():
    """Acting and training see the same latent: replaying the policy's own trajectory with
    action[t] = the action chosen at step t-1 (zeros at is_first) gives the same deter."""
    agent = make_agent("vector", "dreamerv2")
    rssm = agent.world_model.rssm
    sharpen_posterior(rssm)
    policy = agent.policy()
    n, steps = 2, 6
    gen = torch.Generator().manual_seed(0)
    obs = make_obs("vector", (n, steps), gen)
    is_first = torch.zeros(n, steps, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[1, 3] = True
    torch.manual_seed(0)
    state = policy.initial(n)
    deters, chosen = [], []
    for t in range(steps):
        state, action = policy(state, obs[:, t], is_first[:, t])
        deters.append(state[0]["deter"])
        chosen.append(action)
    chosen = torch.stack(chosen, 1)
    replay_action = torch.cat([torch.zeros(n, 1, A), chosen[:, :-1]], 1)
    replay_action[is_first] = 0
    with torch.no_grad():
        torch.manual_seed(1)
        post, _ = rssm.observe(agent.world_model.encoder(obs), replay_action, is_first)
    assert bool((post["logits"].softmax(-1).amax(-1) == 1).all())  # deterministic posteriors
    torch.testing.assert_close(post["deter"], torch.stack(deters, 1), rtol=1e-5, atol=1e-6)


def test_a_bf16_autocast_update_runs_on_the_cpu_with_return_normalisation():
    """precision=bf16: torch.quantile refuses bf16 input, so the return scale's percentiles
    are taken in float32; one CPU update exercises the path no GPU is needed for."""
    agent = make_agent("vector", "dreamerv3")
    batch = make_batch("vector", b=2, t=8)
    with torch.autocast("cpu", torch.bfloat16):
        out = agent.update(batch)
    assert_finite_scalars(out)
    returns = torch.randn(64).to(torch.bfloat16)
    scale, low_high = percentile_scale(returns, None)
    assert low_high.dtype == torch.float32 and scale >= 1.0


# --- 9. head settings and the authors' details ----------------------------------------------

@pytest.mark.parametrize("kind", ["vector", "image"])
def test_reconstruction_scale_follows_the_setting(kind):
    """recon=gaussian (DreamerV2's unit-Gaussian NLL) is 0.5 x sum of squares, recon=mse
    (DreamerV3) the plain sum: on the same weights the second is exactly twice the first."""
    losses = {}
    for recon in ("gaussian", "mse"):
        agent = make_agent(kind, "dreamerv3", overrides=[f"world_model.recon={recon}"])
        torch.manual_seed(1)
        losses[recon] = float(agent.world_model.loss(make_batch(kind))[1]["recon_loss"].detach())
    assert losses["mse"] == pytest.approx(2 * losses["gaussian"], rel=1e-5)
    assert config("dreamerv2").world_model.recon == "gaussian"
    assert config("dreamerv3").world_model.recon == "mse"


def test_twohot_heads_combine_with_the_balanced_kl():
    agent = make_agent("vector", "dreamerv2", overrides=[
        "world_model.reward_head=symlog_twohot", "behavior.critic_head=symlog_twohot"])
    assert agent.world_model.reward_head.twohot and agent.task_behavior.critic.twohot
    torch.manual_seed(0)
    batch = make_batch()
    _, metrics, post = agent.world_model.loss(batch)
    _, prior = agent.world_model.rssm.observe(agent.world_model.encoder(batch["obs"]),
                                              batch["action"], batch["is_first"])
    # Not a replay: recompute the balanced KL on the same posteriors.
    from learner.maths import kl_balanced
    expected, _ = kl_balanced(post["logits"], agent.world_model.rssm.prior_logits(post["deter"]),
                              0.8, 0.0, mask=batch["valid"].float())
    assert float(metrics["kl_loss"]) == pytest.approx(float(expected), rel=1e-5)


def test_a_sequence_sampled_mid_episode_starts_like_an_episode():
    """The first step of every sampled sequence is a start: the zero state, and its action
    (which led from a state the sequence does not hold) is ignored, is_first or not."""
    batch = make_batch()
    batch["is_first"][:, 0] = False
    batch["action"][:, 0] = F.one_hot(torch.tensor([1, 2]), A).float()
    other = {**batch, "action": batch["action"].clone()}
    other["action"][:, 0] = F.one_hot(torch.tensor([3, 0]), A).float()
    results = []
    for b in (batch, other):
        agent = make_agent("vector", "dreamerv3")
        torch.manual_seed(0)
        results.append(agent.update(b))
    assert results[0] == results[1]


def test_rssm_hidden_width_is_its_own_setting():
    cfg = config(overrides=["model.hidden=48"])
    rssm = RSSM(A, 16, cfg.model)
    assert cfg.model.units == 128
    assert rssm.img_in_stoch.out_features == rssm.obs_deter.out_features == 48
    assert load(["minigrid3"]).model.hidden == 1024  # the authors' DreamerV2 RSSM


def test_plan2explore_ensemble_heads_are_4_x_400_by_default():
    cfg = load(["p2e"])
    members = Plan2Explore(64, A, 32, cfg).net
    widths = [m.weight.shape[-1] for m in members if hasattr(m, "weight")]
    assert widths == [400, 400, 400, 400, 32]
    assert [m.weight.shape[0] for m in members if hasattr(m, "weight")] == [10] * 5


def _bias_actor(actor, action):
    with torch.no_grad():
        actor[-1].weight.zero_()
        actor[-1].bias.fill_(-10.0)
        actor[-1].bias[action] = 10.0


def test_separate_policies_collect_with_the_explorer_and_evaluate_the_task_actor():
    """plan2explore.separate_policies: workers act with the exploration actor, the evaluator
    (greedy) with the task actor; both travel in the published acting weights."""
    agent = make_agent("vector", "p2e", overrides=["plan2explore.separate_policies=true"])
    _bias_actor(agent.explore_behavior.actor, 1)
    _bias_actor(agent.task_behavior.actor, 2)
    weights = agent.policy().state_dict()
    fresh = make_agent("vector", "p2e", overrides=["plan2explore.separate_policies=true"],
                       seed=5).policy()
    fresh.load_acting_weights(weights)
    obs = make_obs("vector", (3,), torch.Generator().manual_seed(0))
    first = torch.ones(3, dtype=torch.bool)
    _, collect = fresh(fresh.initial(3), obs, first)
    _, evaluate = fresh(fresh.initial(3), obs, first, evaluate=True)
    assert collect.argmax(-1).tolist() == [1, 1, 1]
    assert evaluate.argmax(-1).tolist() == [2, 2, 2]
    # One actor (the default): both roles use it, and it is published once.
    single = make_agent("vector", "p2e").policy()
    assert not any(k.startswith("task_actor.") for k in single.state_dict())


def test_separate_explorer_learns_the_mixed_reward_and_the_task_actor_the_task_reward():
    """DreamerV2's Plan2Explore reward, expl_intr_scale x r_i + expl_extr_scale x r_e, is the
    explorer's also with separate policies; the task actor's is the task reward alone."""
    agent = make_agent("vector", "p2e", overrides=["plan2explore.separate_policies=true",
                                                   "plan2explore.intrinsic=0.3",
                                                   "plan2explore.extrinsic=0.7"])
    feat = torch.randn(6, 5, agent.world_model.rssm.feat_dim)
    actions = F.one_hot(torch.randint(0, A, (6, 5)), A).float()
    rewards = {name: fn(feat, actions) for name, _, fn in agent._behaviors()}
    with torch.no_grad():
        extrinsic = agent.world_model.reward(feat)
        intrinsic = agent.explore.intrinsic(feat, actions)
        torch.testing.assert_close(rewards["task"], extrinsic)
        torch.testing.assert_close(rewards["explore"], 0.3 * intrinsic + 0.7 * extrinsic)


@pytest.mark.parametrize("scheme", ["glorot_uniform", "trunc_normal"])
def test_weights_are_initialised_as_the_authors_do(scheme):
    agent = make_agent("vector", "dreamerv3", overrides=[f"model.init={scheme}"])
    layer = agent.world_model.rssm.gru.project  # a [3 x 128, 128 + 128] linear
    fan_in, fan_out = layer.weight.shape[1], layer.weight.shape[0]
    w = layer.weight.detach()
    if scheme == "glorot_uniform":
        limit = math.sqrt(6 / (fan_in + fan_out))
        assert w.abs().max() <= limit and w.std() == pytest.approx(limit / math.sqrt(3), rel=0.05)
    else:
        std = math.sqrt(2 / (fan_in + fan_out)) / 0.87962566103423978
        assert w.abs().max() <= 2 * std and w.std() == pytest.approx(std * 0.87962566, rel=0.05)
    assert all(not m.bias.any() for m in agent.modules()
               if isinstance(m, torch.nn.Linear) and m.bias is not None)
    assert not agent.world_model.reward_head.net[-1].weight.any()  # two-hot heads stay zero
    critic, slow = agent.task_behavior.critic, agent.task_behavior.slow_critic
    assert _equal(_params(critic), _params(slow))


def test_weight_decay_shrinks_every_weight_before_the_adam_step():
    """DreamerV2's optimiser: w <- (1 - wd) w, then Adam, so the difference between updates
    with and without decay is -wd x w (the gradient is taken before the decay)."""
    results = []
    for decay in (0.0, 0.01):
        agent = make_agent("vector", "dreamerv2", overrides=[f"model.weight_decay={decay}"])
        before = _params(agent.world_model)
        torch.manual_seed(0)
        agent.update(make_batch())
        results.append(_params(agent.world_model))
    for w0, plain, decayed in zip(before, *results):
        torch.testing.assert_close(decayed - plain, -0.01 * w0, rtol=1e-4, atol=1e-6)
    assert load(["dreamerv2"]).model.weight_decay == 1e-6
    assert load(["dreamerv3"]).model.weight_decay == 0.0
