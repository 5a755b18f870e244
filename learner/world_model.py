"""Encoder, RSSM, decoder and reward/continue heads; each head's output and loss is a setting
(`world_model.kl`, `recon`, `reward_head`, `reward_clip`, `head_inputs`), the presets pick them.

Batch (from the replay server): obs [B, T, ...], action [B, T, A] one-hot, reward [B, T],
is_first / is_terminal [B, T] bool, valid [B, T] bool (false on padding).
"""

import torch
from torch import nn
from torch.nn import functional as F

from learner.maths import (kl_balanced, kl_free_bits, masked_mean, symexp, symlog, twohot_bins,
                           twohot_loss, twohot_mean)
from learner.nets import OneHotFeat, make_encoder_decoder, mlp
from learner.rssm import RSSM

BATCH_FIELDS = ("obs", "action", "reward", "is_first", "is_terminal")


class ScalarHead(nn.Module):
    """An MLP predicting a scalar. output "mse": the value, loss 0.5 x squared error (a unit
    Gaussian's NLL); "symlog_twohot": 255 logits over symlog bins, zero-initialised, loss the
    cross-entropy against the two-hot target."""

    def __init__(self, feat: int, model, output: str):
        super().__init__()
        self.twohot = twohot = output == "symlog_twohot"
        self.net = mlp(feat, 255 if twohot else 1, model.units, model.layers, model.norm,
                       model.act, zero_out=twohot)
        if twohot:
            self.register_buffer("bins", twohot_bins(), persistent=False)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """The predicted value [*]."""
        return self.mean(self.net(feat))

    def loss(self, feat: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Per element [*]; targets carry no gradient."""
        return self.nll(self.net(feat), target)

    def mean(self, out: torch.Tensor) -> torch.Tensor:
        """The value [*] that the net's output [*, 1 or K] predicts."""
        return symexp(twohot_mean(out, self.bins)) if self.twohot else out.squeeze(-1)

    def nll(self, out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """`loss` from the net's output [*, 1 or K]: one forward can serve several targets."""
        target = target.detach()
        if self.twohot:
            return twohot_loss(out, symlog(target), self.bins)
        return 0.5 * (out.squeeze(-1) - target).pow(2)


class WorldModel(nn.Module):
    def __init__(self, obs_shape: tuple[int, ...], obs_dtype: str, action_dim: int, config):
        super().__init__()
        model, self.cfg = config.model, config.world_model
        feat = model.deter + model.stoch * model.classes
        self.encoder, self.decoder = make_encoder_decoder(obs_shape, obs_dtype, feat, model)
        self.rssm = RSSM(action_dim, self.encoder.out_dim, model)
        # dreamerv3's `inputs` of reward_head and cont_head: [deter, stoch] or [deter] alone.
        self.deter_heads = self.cfg.head_inputs == "deter"
        head = model.deter if self.deter_heads else feat
        self.reward_head = ScalarHead(head, model, self.cfg.reward_head)
        # The squared-error decoders' scale: 0.5 makes it -log N(x; mean, 1) up to a constant.
        self.recon_scale = 0.5 if self.cfg.recon == "gaussian" else 1.0
        self.cont_head = None if self.cfg.recon_only else mlp(
            head, 1, model.units, model.layers, model.norm, model.act)
        self.obs_shape, self.obs_dtype, self.action_dim = tuple(obs_shape), obs_dtype, action_dim

    def reward_target(self, reward: torch.Tensor) -> torch.Tensor:
        return torch.tanh(reward) if self.cfg.reward_clip == "tanh" else reward

    def head_input(self, feat: torch.Tensor | OneHotFeat) -> torch.Tensor | OneHotFeat:
        """What the reward and continue heads see of features [*, F]: all, or deter [*, D]. With
        deter alone they predict from what the prior knows before the step's observation, so
        imagination gets the rewards of steps whose frames say nothing (NLE's blank last frame)."""
        if not self.deter_heads:
            return feat
        return feat.deter if isinstance(feat, OneHotFeat) else feat[..., :self.rssm.deter]

    def reward(self, feat: torch.Tensor | OneHotFeat) -> torch.Tensor:
        """The predicted reward [*] of arriving at states with features [*, F]."""
        return self.reward_head(self.head_input(feat))

    def cont(self, feat: torch.Tensor | OneHotFeat) -> torch.Tensor:
        """Probability that the state is not terminal, [*]."""
        if self.cont_head is None:
            return torch.ones(feat.shape[:-1], device=feat.device)
        return torch.sigmoid(self.cont_head(self.head_input(feat)).squeeze(-1))

    @torch.compiler.disable  # reads values (the grid check) and raises: not for a graph
    def check_batch(self, batch: dict[str, torch.Tensor]) -> None:
        """Raises ValueError naming the field when the batch does not fit the model."""
        missing = [k for k in BATCH_FIELDS if k not in batch]
        if missing:
            raise ValueError(f"batch: missing fields {missing}; the model needs {list(BATCH_FIELDS)}")
        reference = next((k for k in ("reward", "is_first") if batch[k].dim() == 2), None)
        if reference is None:
            raise ValueError(f"batch['reward']: shape {list(batch['reward'].shape)}, expected [B, T]")
        b, t = batch[reference].shape
        expected = {"obs": (b, t, *self.obs_shape), "action": (b, t, self.action_dim),
                    "reward": (b, t), "is_first": (b, t), "is_terminal": (b, t)}
        if "valid" in batch:
            expected["valid"] = (b, t)
        for name, shape in expected.items():
            if tuple(batch[name].shape) != shape:
                raise ValueError(f"batch['{name}']: shape {list(batch[name].shape)}, the model "
                                 f"expects {list(shape)} (B={b}, T={t})")
        values = getattr(self.encoder, "values", None)  # grid encoders embed ids < values
        if values is not None and int(batch["obs"].max()) >= values:
            raise ValueError(f"batch['obs']: grid value {int(batch['obs'].max())} >= "
                             f"model.grid_values = {values}; raise model.grid_values")

    def loss(self, batch: dict[str, torch.Tensor], state: dict | None = None
             ) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """(scalar loss, metrics, posterior states [B, T, ...])."""
        self.check_batch(batch)
        mask = batch["valid"].float() if "valid" in batch else torch.ones_like(batch["reward"])
        embed = self.encoder(batch["obs"])
        post, prior = self.rssm.observe(embed, batch["action"].float(), batch["is_first"], state)
        feat = self.rssm.feat(post)
        recon = masked_mean(self.decoder.loss(feat, batch["obs"]), mask)
        if self.decoder.squared_error:
            recon = self.recon_scale * recon
        head_feat = self.head_input(feat.detach() if self.cfg.recon_only else feat)
        reward = masked_mean(self.reward_head.loss(
            head_feat, self.reward_target(batch["reward"].float())), mask)
        loss = recon + self.cfg.reward_scale * reward
        metrics = {"recon_loss": recon, "reward_loss": reward}
        if self.cont_head is not None:
            target = 1.0 - batch["is_terminal"].float()
            cont = masked_mean(F.binary_cross_entropy_with_logits(
                self.cont_head(head_feat).squeeze(-1), target, reduction="none"), mask)
            loss = loss + self.cfg.cont_scale * cont
            metrics["cont_loss"] = cont
        if self.cfg.kl == "free_bits":
            kl_loss, kl = kl_free_bits(post["logits"], prior["logits"], self.cfg.kl_free,
                                     self.cfg.kl_dyn, self.cfg.kl_rep, mask=mask)
        else:
            kl_loss, kl = kl_balanced(post["logits"], prior["logits"], self.cfg.kl_balance,
                                     self.cfg.kl_free, mask=mask)
        loss = loss + self.cfg.kl_scale * kl_loss
        metrics.update(kl_loss=kl_loss, kl=masked_mean(kl, mask),
                       post_entropy=masked_mean(_entropy(post["logits"]), mask),
                       prior_entropy=masked_mean(_entropy(prior["logits"]), mask))
        return loss, metrics, post


def _entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy of [*, S, C] categoricals, summed over S -> [*]."""
    logp = logits.log_softmax(-1)
    return -(logp.exp() * logp).sum((-2, -1))
