"""Fixed random episode embeddings for coverage-maximisation admission.

Coverage maximisation (Isele & Cosgun 2018, as used by Continual-Dreamer)
scores an incoming episode by how far its embedding lies from the stored
episodes' embeddings. The embedding network is seeded and never trained: it
only has to map similar episodes to nearby points, and it must not drift, or
priorities computed at different times would not be comparable.

The paper embeds the 64x64 RGB sequence with a ConvLSTM (64 filters, 3x3) and
keeps the whole final cell state (64x64x64 floats, 1 MiB per episode). This
module keeps the idea but shrinks it: frames are average-pooled to ~16x16, the
cell has 32 channels, and its final state is pooled to 4x4, giving 512 floats.
Non-image fields go through a small random MLP instead (128 floats); a field
of over 4096 numbers per step is first averaged over runs of consecutive
elements down to at most 4096, so the weights stay under 5 MB whatever its size.
Both paths convert an episode to float32 a chunk of steps at a time (~16 MB),
so their memory does not grow with T times the field size.

Measured on one core of a 2-core AMD EPYC VM (OPENBLAS_NUM_THREADS=1), T=100:
64x64x3 uint8 images ~118 ms (~95 ms with both cores), 7x7x3 uint8 symbolic
grids ~0.5 ms. Over half of the image cost is the recurrent 3x3 convolution
(9.4M multiply-adds per step), so hidden channels or pooled size are the knobs.

With the forget-gate bias of +1 the final cell state mostly reflects the last
~10 frames: replacing the first half of a 100-frame episode moves its
embedding by under 1% of what replacing all of it does. So the ConvLSTM runs
over an episode's last 64 frames only, which bounds its cost per episode
(~75 ms at 64x64x3), and frames under 16x16 take the MLP path: a client
choosing tiny frames cannot make the per-frame loop cost ~6 us per byte.

Outputs are bit-identical for the same seed and input on the same machine and
numpy build; a different BLAS kernel (another CPU) may change the last bits.
"""

from collections.abc import Iterator

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

_HIDDEN = 32  # ConvLSTM cell channels
_POOLED = 4  # final cell state is pooled to _POOLED x _POOLED
_MLP_SIZES = (256, 64)
_MLP_MAX_INPUTS = 4096  # per-step numbers the MLP sees; larger fields are block-averaged
_CHUNK_BYTES = 16 << 20  # float32 working memory per chunk of steps
# The ConvLSTM's cost is per frame, not per byte, so small or many frames are what a client
# could make expensive: smaller "images" take the vectorised MLP path, and only an episode's
# last frames are run (its final cell state reflects little more than those anyway).
_MIN_IMAGE = 16
_LAST_FRAMES = 64
_EPS = 1e-12


def _avg_pool(x: np.ndarray, fh: int, fw: int) -> np.ndarray:
    """Average fh x fw blocks over axes -3, -2 of x, cropping any remainder."""
    h, w = x.shape[-3] // fh, x.shape[-2] // fw
    x = x[..., : h * fh, : w * fw, :]
    x = x.reshape(*x.shape[:-3], h, fh, w, fw, x.shape[-1])
    return x.sum(axis=-4).sum(axis=-2) / (fh * fw)  # ~4x faster than one two-axis mean


def _patches3x3(padded: np.ndarray) -> np.ndarray:
    """Rows of all 3x3 patches of padded [..., H+2, W+2, K]: [N*H*W, 9*K].

    A 'same' 3x3 convolution of the unpadded array is then one matmul.
    """
    windows = sliding_window_view(padded, (3, 3), axis=(-3, -2))  # [..., H, W, K, 3, 3]
    windows = np.moveaxis(windows, -3, -1)  # channels innermost: makes the copy below ~4x faster
    return windows.reshape(-1, 9 * padded.shape[-1])


def _sigmoid(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):  # exp(-x) -> inf for x << 0 still gives the right 0.0
        return 1.0 / (1.0 + np.exp(-x))


def _l2_normalise(v: np.ndarray) -> np.ndarray:
    return (v / max(float(np.linalg.norm(v)), _EPS)).astype(np.float32)


class EpisodeEmbedder:
    """Embeds an episode array [T, *field_shape] into a unit vector of length `dim`.

    Image fields (H, W, C) with C in {1, 3, 4} and H, W >= 16 use a ConvLSTM;
    everything else uses a per-step MLP. Smaller "images" such as 7x7x3
    MiniGrid observations are symbolic grids, so they take the MLP path.
    """

    def __init__(self, field_shape: tuple[int, ...], seed: int = 0):
        self.field_shape = tuple(field_shape)
        rng = np.random.default_rng(seed)
        fs = self.field_shape
        self.is_image = (len(fs) == 3 and fs[2] in (1, 3, 4)
                         and fs[0] >= _MIN_IMAGE and fs[1] >= _MIN_IMAGE)
        if self.is_image:
            height, width, channels = fs
            self._pool = (max(1, height // 16), max(1, width // 16))
            self._pooled = pooled_h, pooled_w = height // self._pool[0], width // self._pool[1]
            self._out_pool = (pooled_h // _POOLED, pooled_w // _POOLED)
            # One kernel per gate (input, forget, output, candidate): four
            # [9K, 32] matmuls run ~2.5x faster than one [9K, 128] one under
            # single-threaded OpenBLAS. Input and recurrent kernels are scaled
            # by their own fan-in so the few image channels are not drowned
            # out by the 32 hidden ones.
            self._w_x = [self._normal(rng, 9 * channels, _HIDDEN) for _ in range(4)]
            self._w_h = [self._normal(rng, 9 * _HIDDEN, _HIDDEN) for _ in range(4)]
            self._bias = [0.0, 1.0, 0.0, 0.0]  # forget gate starts mostly open
            self.dim = _POOLED * _POOLED * _HIDDEN
            patches_and_gates = pooled_h * pooled_w * (9 * channels + 4 * _HIDDEN)
            floats_per_step = height * width * channels + patches_and_gates
        else:
            size = int(np.prod(fs))
            self._block = max(1, -(-size // _MLP_MAX_INPUTS))  # 1: no averaging
            self._block_starts = np.arange(0, size, self._block)
            self._block_sizes = np.diff(self._block_starts, append=size).astype(np.float32)
            sizes = (len(self._block_starts), *_MLP_SIZES)
            self._mlp = [self._normal(rng, n_in, n_out) for n_in, n_out in zip(sizes, sizes[1:])]
            self.dim = 2 * _MLP_SIZES[-1]
            floats_per_step = size + sum(sizes)
        self._chunk_steps = max(1, _CHUNK_BYTES // (4 * floats_per_step))

    @staticmethod
    def _normal(rng: np.random.Generator, fan_in: int, fan_out: int) -> np.ndarray:
        return (rng.standard_normal((fan_in, fan_out)) / np.sqrt(fan_in)).astype(np.float32)

    def __call__(self, episode: np.ndarray) -> np.ndarray:
        episode = np.asarray(episode)
        if episode.ndim == 0 or episode.shape[1:] != self.field_shape or episode.shape[0] == 0:
            expected = ", ".join(["T", *map(str, self.field_shape)])
            raise ValueError(
                f"expected an episode of shape [{expected}] with T >= 1, got {episode.shape}"
            )
        if self.is_image:
            return self._convlstm(episode[-_LAST_FRAMES:])
        return self._mlp_features(episode)

    def _chunks(self, episode: np.ndarray) -> Iterator[np.ndarray]:
        return (episode[start:start + self._chunk_steps]
                for start in range(0, len(episode), self._chunk_steps))

    def _convlstm(self, episode: np.ndarray) -> np.ndarray:
        h, w = self._pooled
        # The hidden state lives inside a zero border, which is the 'same' padding.
        padded_hidden = np.zeros((h + 2, w + 2, _HIDDEN), np.float32)
        cell = np.zeros((h * w, _HIDDEN), np.float32)
        for chunk in self._chunks(episode):
            frames = chunk.astype(np.float32)
            if chunk.dtype == np.uint8:
                frames /= 255.0
            frames = _avg_pool(frames, *self._pool)
            steps = len(frames)
            # The input part of every gate pre-activation does not depend on the
            # recurrent state, so it is computed for a whole chunk of steps at once.
            x_patches = _patches3x3(np.pad(frames, [(0, 0), (1, 1), (1, 1), (0, 0)]))
            x_gates = [(x_patches @ k + b).reshape(steps, h * w, _HIDDEN)
                       for k, b in zip(self._w_x, self._bias)]
            for t in range(steps):
                h_patches = _patches3x3(padded_hidden)
                i, f, o, g = (x_gate[t] + h_patches @ k for x_gate, k in zip(x_gates, self._w_h))
                cell = _sigmoid(f) * cell + _sigmoid(i) * np.tanh(g)
                padded_hidden[1:-1, 1:-1] = (_sigmoid(o) * np.tanh(cell)).reshape(h, w, _HIDDEN)
        ph, pw = self._out_pool
        cell = cell.reshape(h, w, _HIDDEN)[: _POOLED * ph, : _POOLED * pw]
        return _l2_normalise(_avg_pool(cell, ph, pw).ravel())

    def _mlp_features(self, episode: np.ndarray) -> np.ndarray:
        per_step = []
        for chunk in self._chunks(episode.reshape(len(episode), -1)):
            if self._block == 1:
                features = chunk.astype(np.float32)
            else:
                blocks = np.add.reduceat(chunk, self._block_starts, axis=1, dtype=np.float32)
                features = blocks / self._block_sizes
            for weights in self._mlp:
                features = np.tanh(features @ weights)
            per_step.append(features)
        features = np.concatenate(per_step)
        # Mean summarises the whole episode; the last step keeps some notion
        # of where it ended up, which a mean alone would blur away.
        return _l2_normalise(np.concatenate([features.mean(axis=0), features[-1]]))


def median_distance(embedding: np.ndarray, others: np.ndarray) -> float:
    """Median Euclidean distance from embedding [D] to each row of others [N, D].

    Returns 0.0 for N == 0: an episode arriving in an empty buffer has nothing
    to be far from, and the buffer keeps it anyway since it is under capacity.
    """
    if len(others) == 0:
        return 0.0
    return float(np.median(np.linalg.norm(np.asarray(others) - embedding, axis=1)))
