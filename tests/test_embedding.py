import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from replay_server.embedding import EpisodeEmbedder, median_distance

IMAGE = (64, 64, 3)
SYMBOLIC = (7, 7, 3)


def image_episode(rng: np.random.Generator, steps: int = 12) -> np.ndarray:
    """Random frames with 4x4-pixel blocks, so the structure survives the 16x16 pooling."""
    blocks = rng.integers(0, 256, (steps, 16, 16, 3), dtype=np.uint8)
    return blocks.repeat(4, axis=1).repeat(4, axis=2)


def symbolic_episode(rng: np.random.Generator, steps: int = 50) -> np.ndarray:
    """MiniGrid-like grids: small integer codes per cell."""
    return rng.integers(0, 11, (steps, *SYMBOLIC), dtype=np.uint8)


def wide_episode(rng: np.random.Generator, steps: int = 20) -> np.ndarray:
    """Steps of 20000 numbers, which the MLP sees averaged in blocks of 5."""
    return rng.integers(0, 256, (steps, 20_000), dtype=np.uint8)


def near_duplicate(rng: np.random.Generator, episode: np.ndarray, kind: str) -> np.ndarray:
    if kind == "image":  # +-2 grey levels of pixel noise
        noise = rng.integers(-2, 3, episode.shape)
    else:  # bump a few cells of a few steps by one
        noise = np.zeros(episode.shape, np.int64)
        noise.reshape(-1)[rng.choice(episode.size, 10, replace=False)] = 1
    return np.clip(episode.astype(np.int64) + noise, 0, 255).astype(np.uint8)


@pytest.mark.parametrize(
    ("field_shape", "dtype", "dim"),
    [
        (IMAGE, np.uint8, 512),
        ((32, 48, 1), np.float32, 512),  # non-square float frames, 1 channel; W pooled by 3
        (SYMBOLIC, np.uint8, 128),
        ((17,), np.float32, 128),
        ((5,), np.bool_, 128),
        ((), np.float64, 128),
    ],
)
def test_shape_dtype_and_unit_norm(field_shape, dtype, dim):
    rng = np.random.default_rng(0)
    episode = (rng.random((9, *field_shape)) * 3).astype(dtype)
    embedder = EpisodeEmbedder(field_shape)
    embedding = embedder(episode)
    assert embedder.dim == dim
    assert embedding.shape == (dim,)
    assert embedding.dtype == np.float32
    assert np.linalg.norm(embedding) == pytest.approx(1.0, abs=1e-5)


def test_image_kind_only_for_large_enough_images():
    assert EpisodeEmbedder(IMAGE).is_image
    assert not EpisodeEmbedder(SYMBOLIC).is_image  # 7x7 grids are symbolic
    assert not EpisodeEmbedder((64, 64, 2)).is_image
    assert not EpisodeEmbedder((64, 64)).is_image


@pytest.mark.parametrize("field_shape", [IMAGE, SYMBOLIC])
def test_all_zero_episode_gives_finite_embedding(field_shape):
    embedding = EpisodeEmbedder(field_shape)(np.zeros((5, *field_shape), np.uint8))
    assert np.all(np.isfinite(embedding))


@pytest.mark.parametrize("field_shape", [IMAGE, SYMBOLIC])
def test_deterministic_per_seed(field_shape):
    episode = np.random.default_rng(1).integers(0, 256, (6, *field_shape), dtype=np.uint8)
    first = EpisodeEmbedder(field_shape, seed=3)(episode)
    assert first.tobytes() == EpisodeEmbedder(field_shape, seed=3)(episode).tobytes()
    assert not np.allclose(first, EpisodeEmbedder(field_shape, seed=4)(episode), atol=1e-3)


def test_deterministic_across_processes():
    script = (
        "import numpy as np; from replay_server.embedding import EpisodeEmbedder\n"
        "for shape in [(64, 64, 3), (7, 7, 3)]:\n"
        "    episode = np.random.default_rng(1).integers(0, 256, (6, *shape), dtype=np.uint8)\n"
        "    print(EpisodeEmbedder(shape, seed=3)(episode).tobytes().hex())\n"
    )
    child = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    for shape, child_hex in zip([IMAGE, SYMBOLIC], child.stdout.split(), strict=True):
        episode = np.random.default_rng(1).integers(0, 256, (6, *shape), dtype=np.uint8)
        assert EpisodeEmbedder(shape, seed=3)(episode).tobytes().hex() == child_hex


@pytest.mark.parametrize(
    ("field_shape", "bad_shape", "expected"),
    [
        (IMAGE, (4, 64, 64, 4), r"\[T, 64, 64, 3\]"),
        (IMAGE, (0, 64, 64, 3), r"T >= 1"),
        (SYMBOLIC, (7, 7, 3), r"\[T, 7, 7, 3\]"),  # a single step, missing the time axis
        ((), (), r"\[T\]"),
        ((), (0,), r"T >= 1"),
    ],
)
def test_rejects_wrong_shapes(field_shape, bad_shape, expected):
    with pytest.raises(ValueError, match=expected):
        EpisodeEmbedder(field_shape)(np.zeros(bad_shape, np.uint8))


@pytest.mark.parametrize(
    ("field_shape", "make_episode", "kind"),
    [(IMAGE, image_episode, "image"), (SYMBOLIC, symbolic_episode, "symbolic"),
     ((20_000,), wide_episode, "symbolic")],
)
def test_near_duplicates_are_closer_than_distinct_episodes(field_shape, make_episode, kind):
    rng = np.random.default_rng(2)
    embedder = EpisodeEmbedder(field_shape)
    base = make_episode(rng)
    duplicates = np.stack([embedder(near_duplicate(rng, base, kind)) for _ in range(10)])
    distinct = np.stack([embedder(make_episode(rng)) for _ in range(10)])

    duplicate_scores = [
        median_distance(d, np.delete(duplicates, i, axis=0)) for i, d in enumerate(duplicates)
    ]
    distinct_scores = [median_distance(d, duplicates) for d in distinct]
    assert max(duplicate_scores) * 5 < min(distinct_scores)


def test_frame_order_matters_for_images():
    rng = np.random.default_rng(3)
    embedder = EpisodeEmbedder(IMAGE)
    episode = image_episode(rng)
    forward, backward = embedder(episode), embedder(episode[::-1])
    unrelated = embedder(image_episode(rng))
    # Reversal moves the embedding about as far as an unrelated episode would.
    assert np.linalg.norm(forward - backward) > 0.5 * np.linalg.norm(forward - unrelated)


def test_median_distance():
    others = np.array([[3.0, 4.0], [0.0, 1.0], [6.0, 8.0], [0.0, 0.0]])  # distances 5, 1, 10, 0
    assert median_distance(np.zeros(2), others) == pytest.approx(3.0)  # median of 0, 1, 5, 10
    assert median_distance(np.zeros(2), others[:3]) == pytest.approx(5.0)
    assert median_distance(np.zeros(2), np.zeros((0, 2))) == 0.0


@pytest.mark.parametrize("field_shape", [(1_500_000,), (1000, 1000, 2), (1000, 1000, 3)])
def test_huge_fields_embed_in_bounded_memory(field_shape):
    episode = np.random.default_rng(4).integers(0, 256, (16, *field_shape), dtype=np.uint8)
    tracemalloc.start()
    try:
        embedder = EpisodeEmbedder(field_shape, seed=0)
        first = embedder(episode)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # Unbounded, the MLP's first layer alone was 1.5-2 M x 256 floats and the ConvLSTM held the
    # whole episode as float32 (192 MB); the float32 working memory is now ~16 MB per chunk.
    assert peak < 64 << 20, peak
    if not embedder.is_image:
        assert sum(w.nbytes for w in embedder._mlp) < 5 << 20
    assert np.linalg.norm(first) == pytest.approx(1.0, abs=1e-5)
    assert first.tobytes() == EpisodeEmbedder(field_shape, seed=0)(episode).tobytes()


def test_a_clients_frames_cannot_make_embedding_cost_grow_per_frame():
    """The ConvLSTM's cost is per frame: frames under 16x16 take the vectorised MLP, and only
    an episode's last 64 frames run through it (the cell state forgets the rest anyway)."""
    assert not EpisodeEmbedder((8, 8, 1)).is_image
    assert EpisodeEmbedder((16, 16, 1)).is_image
    rng = np.random.default_rng(0)
    episode = rng.integers(0, 256, (1000, *IMAGE), dtype=np.uint8)
    embed = EpisodeEmbedder(IMAGE)
    assert embed(episode).tobytes() == embed(episode[-64:]).tobytes()
