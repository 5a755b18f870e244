"""Building blocks: MLPs, the LayerNorm GRU, and encoders/decoders chosen by observation shape.

Observation kinds (`obs_kind`), decided by shape and dtype, never by environment name:
    image     uint8 [H, W, C], H and W multiples of 16 (64x64x3 pixels): CNN
    grid      integer [...] (Minigrid's 7x7x3, MiniHack's character/colour crops): embedding per cell, MLP
    vector    float [D]: MLP on symlog(x)
"""

import math
from dataclasses import dataclass
from functools import cached_property

import torch
from torch import nn
from torch.nn import functional as F

from learner.maths import symlog

ACTIVATIONS = {"elu": nn.ELU, "silu": nn.SiLU}


def obs_kind(shape: tuple[int, ...], dtype: str) -> str:
    if dtype == "uint8" and len(shape) == 3 and min(shape[:2]) >= 16 and shape[2] in (1, 3, 4):
        if shape[0] % 16 or shape[1] % 16:
            raise ValueError(f"obs: image sides must be multiples of 16 (the CNN halves them "
                             f"4 times), got {list(shape)}; resize, e.g. to 64x64")
        return "image"
    if dtype.startswith(("int", "uint")) or dtype == "bool":
        return "grid"
    if dtype.startswith("float") and len(shape) == 1:
        return "vector"
    raise ValueError(f"obs: no encoder for {dtype} {list(shape)}; expected uint8 [H, W, C] "
                     "images, integer grids or float vectors")


TRUNC_NORMAL_STD = 0.87962566103423978  # std of a unit normal truncated to [-2, 2]


def initialise(module: nn.Module, scheme: str) -> None:
    """Re-initialises the weights of every linear and convolution below `module` (`model.init`):
    glorot_uniform (DreamerV2's Keras default) or trunc_normal (DreamerV3's fan-average
    truncated normal), biases zero; torch keeps PyTorch's own. Zero-initialised output layers
    (the two-hot heads) stay zero, embeddings keep theirs."""
    if scheme == "torch":
        return
    with torch.no_grad():
        for layer in module.modules():
            weight = getattr(layer, "weight", None)
            if isinstance(layer, nn.Embedding) or weight is None or weight.dim() < 2 \
                    or not weight.any():
                continue
            if weight.dim() == 3:  # EnsembleLinear: [K, I, O], each member on its own
                fan_in, fan_out = weight.shape[1], weight.shape[2]
            else:
                fan_in, fan_out = nn.init._calculate_fan_in_and_fan_out(weight)
            if scheme == "glorot_uniform":
                limit = math.sqrt(6.0 / (fan_in + fan_out))
                weight.uniform_(-limit, limit)
            else:
                std = math.sqrt(2.0 / (fan_in + fan_out)) / TRUNC_NORMAL_STD
                nn.init.trunc_normal_(weight, 0.0, std, -2 * std, 2 * std)
            if getattr(layer, "bias", None) is not None:
                layer.bias.zero_()


def copy_weights(module: nn.Module, state: dict[str, torch.Tensor]) -> None:
    """Copies a learner's acting weights into `module` in place (the acting module keeps its
    tensors)."""
    with torch.no_grad():
        for name, tensor in module.state_dict().items():
            tensor.copy_(state[name])


# Below this many rows a product with the dense one-hot is faster than summing columns (one
# thread: 64 rows 0.13 vs 0.24 ms; 1024 rows 5.4 vs 1.3 ms, at the tiny model's sizes).
GATHER_MIN_ROWS = 256


@dataclass(frozen=True)
class OneHotFeat:
    """Model features [deter, stoch] [*, D + S*C] of states whose stoch [*, S, C] is exactly
    one-hot (imagined states, detached posterior samples). A product with them that needs no
    gradient for the weight (`gathers`) sums the S weight columns the one-hots pick instead of
    multiplying by S*C mostly-zero inputs (1024 of the tiny model's 1152): the same sum, rounded
    in another order. Slicing works on the first dim; `dense()` is the tensor."""

    deter: torch.Tensor
    stoch: torch.Tensor

    def __getitem__(self, key: int | slice) -> "OneHotFeat":
        if not isinstance(key, (int, slice)):  # feat[..., 0] would slice stoch, not features
            raise TypeError(f"OneHotFeat: index the first dim only, got {key!r}")
        return OneHotFeat(self.deter[key], self.stoch[key])

    @property
    def shape(self) -> torch.Size:
        groups, classes = self.stoch.shape[-2:]
        return torch.Size((*self.deter.shape[:-1], self.deter.shape[-1] + groups * classes))

    @property
    def device(self) -> torch.device:
        return self.deter.device

    @cached_property
    def index(self) -> torch.Tensor:
        """The column of each group's one [*, S]: s * C + c."""
        groups, classes = self.stoch.shape[-2:]
        offsets = torch.arange(groups, device=self.stoch.device) * classes
        return self.stoch.argmax(-1) + offsets

    def dense(self) -> torch.Tensor:
        return torch.cat([self.deter, self.stoch.flatten(-2)], -1)

    def gathers(self, weight: torch.Tensor) -> bool:
        """Whether a product with `weight` sums columns: without a gradient for it or stoch
        (embedding_bag's backward is slower than a matmul's) and from GATHER_MIN_ROWS rows."""
        wanted = torch.is_grad_enabled() and (weight.requires_grad or self.stoch.requires_grad)
        return not wanted and self.deter[..., 0].numel() >= GATHER_MIN_ROWS


def onehot_linear(index: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """x @ weight.T for x [*, I] one-hot at the columns index [*, S] (S ones per row): the sum
    of those columns of weight [O, I], [*, O]."""
    flat = index.reshape(-1, index.shape[-1])
    out = F.embedding_bag(flat, weight.t().contiguous(), mode="sum")
    return out.reshape(*index.shape[:-1], weight.shape[0])


class FeatLinear(nn.Linear):
    """nn.Linear that also takes `OneHotFeat` (the first layer of every MLP)."""

    def forward(self, x):
        if not isinstance(x, OneHotFeat):
            return super().forward(x)
        if not x.gathers(self.weight):
            return super().forward(x.dense())
        deter = x.deter.shape[-1]
        part = F.linear(x.deter, self.weight[:, :deter], self.bias)
        # In the dtype autocast gave the product (embedding_bag is not autocast).
        return part + onehot_linear(x.index, self.weight[:, deter:].to(part.dtype))


def dense(inp: int, out: int, norm: bool, act: str) -> nn.Sequential:
    return nn.Sequential(FeatLinear(inp, out, bias=not norm),
                         *([nn.LayerNorm(out)] if norm else []), ACTIVATIONS[act]())


def mlp(inp: int, out: int, units: int, layers: int, norm: bool, act: str,
        zero_out: bool = False) -> nn.Sequential:
    """`layers` hidden dense layers, then a linear output (zero-initialised for DreamerV3 heads)."""
    hidden = [dense(inp if i == 0 else units, units, norm, act) for i in range(layers)]
    head = (nn.Linear if layers else FeatLinear)(units if layers else inp, out)
    if zero_out:
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)
    return nn.Sequential(*hidden, head)


class LayerNormGRU(nn.Module):
    """GRU with one fused LayerNorm'd projection and update bias -1 (Hafner's RSSM cell). The
    LayerNorm is there whatever `model.norm` says: the authors' Minigrid runs had no other
    normalisation, but this one always."""

    def __init__(self, inp: int, size: int):
        super().__init__()
        self.project = nn.Linear(inp + size, 3 * size, bias=False)
        self.norm = nn.LayerNorm(3 * size)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        reset, cand, update = self.norm(self.project(torch.cat([x, h], -1))).chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1)
        return update * cand + (1 - update) * h


class ImageEncoder(nn.Module):
    """4 stride-2 convolutions (depth d, 2d, 4d, 8d): [*, H, W, C] uint8 -> [*, E]."""

    def __init__(self, shape: tuple[int, ...], depth: int, norm: bool, act: str):
        super().__init__()
        h, w, c = shape
        layers, channels = [], c
        for i in range(4):
            out = depth * 2 ** i
            layers += [nn.Conv2d(channels, out, 4, 2, 1, bias=not norm),
                       *([nn.GroupNorm(1, out)] if norm else []), ACTIVATIONS[act]()]
            channels = out
        # channels_last: the [*, H, W, C] input is already laid out that way (no copy), and
        # CPU convolutions ran 13 % faster in it.
        self.convs = nn.Sequential(*layers).to(memory_format=torch.channels_last)
        self.out_dim = channels * (h // 16) * (w // 16)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lead = obs.shape[:-3]
        x = obs.reshape(-1, *obs.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0 - 0.5
        return self.convs(x.contiguous(memory_format=torch.channels_last)).flatten(1).reshape(*lead, -1)


class ImageDecoder(nn.Module):
    """Transposed mirror of ImageEncoder: [*, F] -> image mean [*, H, W, C] in [-0.5, 0.5] units."""

    def __init__(self, feat: int, shape: tuple[int, ...], depth: int, norm: bool, act: str):
        super().__init__()
        h, w, c = shape
        self.start = (depth * 8, h // 16, w // 16)
        self.project = nn.Linear(feat, math.prod(self.start))
        layers, channels = [], depth * 8
        for i in reversed(range(4)):
            last = i == 0
            out = c if last else depth * 2 ** (i - 1)
            layers.append(nn.ConvTranspose2d(channels, out, 4, 2, 1, bias=last or not norm))
            if not last:
                layers += [*([nn.GroupNorm(1, out)] if norm else []), ACTIVATIONS[act]()]
            channels = out
        self.convs = nn.Sequential(*layers).to(memory_format=torch.channels_last)
        self.shape = shape

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        lead = feat.shape[:-1]
        x = self.project(feat.reshape(-1, feat.shape[-1])).reshape(-1, *self.start)
        x = self.convs(x.contiguous(memory_format=torch.channels_last))
        return x.permute(0, 2, 3, 1).reshape(*lead, *self.shape)  # NHWC memory: a view

    squared_error = True  # the world model scales it (world_model.recon)

    def loss(self, feat: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Per step: the squared error summed over pixels -> [*]."""
        target = obs.float() / 255.0 - 0.5
        return (self(feat) - target).pow(2).flatten(-3).sum(-1)


class NatureEncoder(nn.Module):
    """The Nature DQN torso IMPALA's and CORA's MiniHack agents use: convolutions 32 8x8/4,
    64 4x4/2, 64 3x3/1, then a 512-unit layer; [*, H, W, C] uint8 -> [*, 512]."""

    def __init__(self, shape: tuple[int, ...]):
        super().__init__()
        h, w, c = shape
        self.convs = nn.Sequential(nn.Conv2d(c, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2),
                                   nn.ReLU(), nn.Conv2d(64, 64, 3, 1), nn.ReLU(), nn.Flatten())
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, c, h, w)).shape[1]
        self.out = nn.Sequential(nn.Linear(flat, 512), nn.ReLU())
        self.out_dim = 512

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lead = obs.shape[:-3]
        x = obs.reshape(-1, *obs.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0
        return self.out(self.convs(x)).reshape(*lead, -1)


class GridEncoder(nn.Module):
    """Categorical grids: each cell value gets an embedding (per channel), then an MLP."""

    def __init__(self, shape: tuple[int, ...], values: int, embed: int, units: int,
                 out: int, norm: bool, act: str):
        super().__init__()
        self.shape, self.values = tuple(shape), values
        channels = shape[-1] if len(shape) > 1 else 1
        self.register_buffer("offsets", torch.arange(channels) * values, persistent=False)
        self.embedding = nn.Embedding(values * channels, embed)
        self.net = nn.Sequential(dense(math.prod(shape) * embed, units, norm, act),
                                 dense(units, out, norm, act))
        self.out_dim = out

    def indices(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.long()
        if len(self.shape) > 1:
            x = x + self.offsets
        return x

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lead = obs.shape[:len(obs.shape) - len(self.shape)]
        return self.net(self.embedding(self.indices(obs)).reshape(*lead, -1))


class GridDecoder(nn.Module):
    """Per-cell categorical logits; the loss is the cross-entropy summed over cells."""

    squared_error = False

    def __init__(self, feat: int, shape: tuple[int, ...], values: int, units: int, layers: int,
                 norm: bool, act: str):
        super().__init__()
        self.shape, self.values = tuple(shape), values
        self.net = mlp(feat, math.prod(shape) * values, units, layers, norm, act)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(feat).reshape(*feat.shape[:-1], *self.shape, self.values)

    def loss(self, feat: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        logits = self(feat)
        nll = F.cross_entropy(logits.reshape(-1, self.values), obs.long().reshape(-1),
                              reduction="none")
        return nll.reshape(obs.shape[:len(obs.shape) - len(self.shape)] + (-1,)).sum(-1)


class VectorEncoder(nn.Module):
    def __init__(self, dim: int, units: int, out: int, norm: bool, act: str):
        super().__init__()
        self.net = nn.Sequential(dense(dim, units, norm, act), dense(units, out, norm, act))
        self.out_dim = out

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(symlog(obs.float()))


class VectorDecoder(nn.Module):
    squared_error = True

    def __init__(self, feat: int, dim: int, units: int, layers: int, norm: bool, act: str):
        super().__init__()
        self.net = mlp(feat, dim, units, layers, norm, act)

    def forward(self, feat):
        return self.net(feat)

    def loss(self, feat: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Per step: the squared error in symlog space, summed over dims -> [*]."""
        return (self(feat) - symlog(obs.float())).pow(2).sum(-1)


def make_encoder(shape, dtype, model) -> nn.Module:
    """The encoder for observations of this shape and dtype ([*, ...obs] -> [*, out_dim])."""
    kind = obs_kind(tuple(shape), dtype)
    if kind == "image":
        return ImageEncoder(shape, model.cnn_depth, model.norm, model.act)
    if kind == "grid":
        return GridEncoder(shape, model.grid_values, model.grid_embed, model.units, model.embed,
                           model.norm, model.act)
    return VectorEncoder(shape[0], model.units, model.embed, model.norm, model.act)


def make_encoder_decoder(shape, dtype, feat_dim, model) -> tuple[nn.Module, nn.Module]:
    """The encoder and decoder for observations of this shape and dtype."""
    encoder, kind = make_encoder(shape, dtype, model), obs_kind(tuple(shape), dtype)
    if kind == "image":
        return encoder, ImageDecoder(feat_dim, shape, model.cnn_depth, model.norm, model.act)
    if kind == "grid":
        return encoder, GridDecoder(feat_dim, shape, model.grid_values, model.units, model.layers,
                                    model.norm, model.act)
    return encoder, VectorDecoder(feat_dim, shape[0], model.units, model.layers, model.norm,
                                  model.act)
