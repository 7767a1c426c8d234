"""The cheap modes' caches: a cached embedding is what the encoder computes (bit for bit when
recomputed, to rounding against the encoder run on every row as the full mode runs it), training
on it gives the full forward's loss terms, and the heads mode's cached tokens give its head terms."""

from __future__ import annotations

import pytest
import torch

from threedoi_ros.checkpoint import synthetic_network
from threedoi_ros.training import TrainingSet, collate, loss_terms
from threedoi_ros.training.cache import (
    EmbeddingSet,
    TensorCache,
    TokenSet,
    cache_embeddings,
    cache_tokens,
    embedding_keys,
)
from threedoi_ros.training.forward import pad_image
from threedoi_ros.training.losses import HEAD_TERMS

from training_data import DATASET, write_tiny_dataset

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = write_tiny_dataset(tmp_path_factory.mktemp("tiny_set"))
    images = TrainingSet(root, DATASET, "train")
    net = synthetic_network("synthetic:tiny:2").requires_grad_(False)
    cache = TensorCache(tmp_path_factory.mktemp("cache"))
    keys = cache_embeddings(net, images, cache, CPU, range(len(images)))
    return net, images, cache, keys


def test_a_cached_embedding_is_the_encoder_output(setup):
    net, images, cache, keys = setup
    with torch.inference_mode():
        every_row = net.image_encoder(pad_image(images.image(0)[None]))
    cached = cache.get(keys[0])
    assert cached.dtype == torch.float32 and cached.shape == (1, 256, 64, 64)
    torch.testing.assert_close(cached, every_row, rtol=1e-5, atol=1e-5)
    assert cache_embeddings(net, images, cache, CPU, [0]) == keys  # found, not recomputed
    assert torch.equal(cache.get(keys[0]), cached)


def test_the_key_differs_per_image_and_changes_with_the_encoder_weights(setup):
    net, images, _, keys = setup
    other = synthetic_network("synthetic:tiny:3")
    assert embedding_keys(other, images, CPU)[0] != keys[0]
    assert len(set(keys)) == len(keys)  # each image its own


def test_training_on_cached_embeddings_gives_the_full_forward_terms(setup):
    net, images, cache, keys = setup
    full = loss_terms(net, collate([images[0]]))
    cached = loss_terms(net, collate([EmbeddingSet(images, cache, keys)[0]]))
    assert set(cached) == set(full)
    for name in full:
        assert float(cached[name]) == pytest.approx(float(full[name]), rel=1e-5, abs=1e-7), name


def test_training_on_cached_tokens_gives_the_head_terms(setup):
    net, images, cache, keys = setup
    tokens = TokenSet(images, cache_tokens(net, images, cache, keys, CPU))
    batch = collate([tokens[0], tokens[1]])
    assert batch["mask_token"].shape == (2, 15, 256)
    heads = loss_terms(net, batch)
    full = loss_terms(net, collate([EmbeddingSet(images, cache, keys)[i] for i in (0, 1)]))
    assert set(heads) == {*HEAD_TERMS, "total"}
    for name in HEAD_TERMS:
        assert float(heads[name]) == pytest.approx(float(full[name]), rel=1e-5, abs=1e-7), name
