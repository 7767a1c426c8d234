"""What the cheap modes compute once and keep on disk: each image's encoder output (the decoders
mode) and each query's mask token (the heads mode).

Caching is exact because the authors augment nothing (docs/training.md, quirk list and "Modes"):
an image's encoder input is a fixed function of its file. A cached tensor is named by a digest of
everything it depends on (the image file's bytes, the frozen weights, the preprocessing, the
device type and the torch version), so a changed input is computed again rather than read stale.
Files are safetensors (no unpickling), written atomically.
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..io.files import atomic_path, sha256_file
from ..network.config import MODEL_HEIGHT
from ..network.mask_decoder import PROPERTY_HEADS
from ..network.model import ThreeDOINet
from .forward import pad_image
from .sample import QUERY_SLOTS, TrainingSet

# What the cached embedding is a function of besides the file and the weights (bump on any change).
PREPROCESSING = (
    "image_to_input (bilinear to 768x1024, ImageNet normalisation, zeros to 1024x1024); fp32 encoder, content_rows=768"
)
TOKENS = "mask decoder transformer, mask token 0, fp32"
HEAD_PREFIXES = tuple(f"mask_decoder.{name}." for name in PROPERTY_HEADS)  # the heads mode trains these


def weights_digest(tensors: Mapping[str, torch.Tensor]) -> str:
    """sha256 over the names, dtypes, shapes and bytes of a state dict, in key order."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def _key(*parts: object) -> str:
    return hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest()


class TensorCache:
    """Tensors on disk under `folder`, one safetensors file per key."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)

    def path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}.safetensors"

    def get(self, key: str) -> torch.Tensor | None:
        """The tensor stored under `key`, or None (absent, or unreadable and to be computed again)."""
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            return load_file(str(path))["tensor"]
        except (SafetensorError, OSError, KeyError):
            return None

    def put(self, key: str, tensor: torch.Tensor) -> None:
        """Store `tensor` under `key` atomically; OSError naming the file if it cannot be written
        (a full disk: safetensors reports it as its own error type)."""
        dest = self.path(key)
        try:
            with atomic_path(dest) as tmp:
                save_file({"tensor": tensor.detach().cpu().contiguous()}, str(tmp))
        except SafetensorError as exc:
            raise OSError(f"{dest}: cannot write the cache ({' '.join(str(exc).split())})") from None

    def get_or_compute(self, key: str, compute: Callable[[], torch.Tensor]) -> torch.Tensor:
        cached = self.get(key)
        if cached is None:
            cached = compute().detach().cpu()
            self.put(key, cached)
        return cached


def embedding_keys(net: ThreeDOINet, images: TrainingSet, device: torch.device) -> list[str]:
    """The cache key of each image's encoder output with `net`'s encoder on `device`."""
    encoder = weights_digest(net.image_encoder.state_dict())
    return [
        _key("embedding", sha256_file(image.path), encoder, PREPROCESSING, device.type, torch.__version__)
        for image in images.images
    ]


def _encode(net: ThreeDOINet, images: TrainingSet, index: int, device: torch.device) -> torch.Tensor:
    """(1, 256, 64, 64): the encoder's output for image `index`, as the predictor computes it."""
    return net.image_encoder(pad_image(images.image(index)[None].to(device)), content_rows=MODEL_HEIGHT)


def cache_embeddings(
    net: ThreeDOINet,
    images: TrainingSet,
    cache: TensorCache,
    device: torch.device,
    indices: Iterable[int],
    progress: Callable[[int], None] = lambda done: None,
) -> list[str]:
    """Compute and store the encoder outputs (1, 256, 64, 64) fp32 of the images `indices` (a
    process's share) that the cache lacks; returns every image's key."""
    keys = embedding_keys(net, images, device)
    with torch.inference_mode():
        for done, i in enumerate(indices, 1):
            cache.get_or_compute(keys[i], functools.partial(_encode, net, images, i, device))
            progress(done)
    return keys


def _mask_tokens(net: ThreeDOINet, embedding: torch.Tensor, points: torch.Tensor, device: torch.device) -> torch.Tensor:
    """(QUERY_SLOTS, 256): mask token 0's output for each of the N points (N, 2), then zeros."""
    context = net.context(embedding.to(device))
    tokens, _ = net.mask_decoder.mask_token(
        context.mask_image, net.prompt_encoder.embed_points(points.to(device).float())
    )
    out = torch.zeros((QUERY_SLOTS, tokens.shape[1]))
    out[: len(points)] = tokens.cpu()
    return out


def cache_tokens(
    net: ThreeDOINet, images: TrainingSet, cache: TensorCache, embeddings: list[str], device: torch.device
) -> list[torch.Tensor]:
    """Each image's (QUERY_SLOTS, 256) fp32 mask-token-0 outputs of its real slots (zeros for the
    padded ones), what the property heads read: the heads mode's inputs. Needs the images'
    embeddings in the cache (`cache_embeddings`)."""
    frozen = {k: v for k, v in net.state_dict().items() if not k.startswith(("image_encoder.", *HEAD_PREFIXES))}
    decoders = weights_digest(frozen)
    tokens = []
    with torch.inference_mode():
        for i, embedding_key in enumerate(embeddings):
            labels = images.labels(i)
            points = labels["keypoints"][labels["valid"]]
            embedding = cache.get(embedding_key)
            if embedding is None:
                raise RuntimeError(f"{images.images[i].name}: its embedding is not in the cache {cache.folder}")
            key = _key("tokens", embedding_key, decoders, points.tolist(), TOKENS, torch.__version__)
            tokens.append(cache.get_or_compute(key, functools.partial(_mask_tokens, net, embedding, points, device)))
    return tokens


class EmbeddingSet(torch.utils.data.Dataset):
    """The training set with each image's cached encoder output (`embedding`, (256, 64, 64)) in
    place of the image: the decoders mode's samples."""

    def __init__(self, images: TrainingSet, cache: TensorCache, keys: list[str]) -> None:
        self.images, self.cache, self.keys = images, cache, keys

    def __len__(self) -> int:
        return len(self.images)

    def embedding(self, index: int) -> torch.Tensor:
        """(1, 256, 64, 64) fp32."""
        embedding = self.cache.get(self.keys[index])
        if embedding is None:
            raise RuntimeError(
                f"{self.images.images[index].name}: its embedding is not in the cache {self.cache.folder}"
            )
        return embedding

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        images = self.images
        return {
            **images.labels(index),
            **images.targets(index),
            **images.depth(index),
            "embedding": self.embedding(index)[0],
        }


class TokenSet(torch.utils.data.Dataset):
    """The labels with each image's cached mask tokens (`mask_token`, (15, 256)): the heads mode's
    samples."""

    def __init__(self, images: TrainingSet, tokens: list[torch.Tensor]) -> None:
        self.images, self.tokens = images, tokens

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {**self.images.labels(index), "mask_token": self.tokens[index]}
