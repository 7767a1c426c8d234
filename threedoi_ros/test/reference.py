"""An independent float64 numpy implementation of the 3DOI forward pass, written from docs/model.md and
SAM's published architecture, used only to check the torch network block by block.

Nothing here imports threedoi_ros: it takes a state dict of numpy arrays and the raw inputs.
"""

from __future__ import annotations

import math

import numpy as np

_erf = np.vectorize(math.erf, otypes=[np.float64])


def gelu(x: np.ndarray) -> np.ndarray:
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


def layer_norm(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, eps: float) -> np.ndarray:
    """Normalise over the last axis."""
    mu = x.mean(axis=-1, keepdims=True)
    var = ((x - mu) ** 2).mean(axis=-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * weight + bias


def channel_norm(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """LayerNorm2d on (C, H, W): normalise each pixel over channels."""
    return layer_norm(x.transpose(1, 2, 0), weight, bias, eps).transpose(2, 0, 1)


def linear(x: np.ndarray, sd: dict, name: str) -> np.ndarray:
    return x @ sd[f"{name}.weight"].T + sd[f"{name}.bias"]


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def bilinear_matrix(src: int, dst: int) -> np.ndarray:
    """(dst, src) weights of 1-D linear resampling with half-pixel centres, edge-clamped."""
    m = np.zeros((dst, src))
    scale = src / dst
    for i in range(dst):
        x = max((i + 0.5) * scale - 0.5, 0.0)
        lo = min(int(math.floor(x)), src - 1)
        hi = min(lo + 1, src - 1)
        frac = x - lo
        m[i, lo] += 1.0 - frac
        m[i, hi] += frac
    return m


def resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of (..., H, W) to (..., h, w)."""
    rows = bilinear_matrix(img.shape[-2], size[0])
    cols = bilinear_matrix(img.shape[-1], size[1])
    return rows @ img @ cols.T


# ---------------------------------------------------------------- input


def preprocess(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, 1024, 1024): normalise, resize to 768x1024, zero-pad the bottom."""
    x = rgb.astype(np.float64).transpose(2, 0, 1) / 255.0
    mean = np.array([0.485, 0.456, 0.406])[:, None, None]
    std = np.array([0.229, 0.224, 0.225])[:, None, None]
    x = (x - mean) / std
    if x.shape[1:] != (768, 1024):
        x = resize(x, (768, 1024))
    out = np.zeros((3, 1024, 1024))
    out[:, :768] = x
    return out


# ---------------------------------------------------------------- image encoder


def rel_bias(q: np.ndarray, rel_h: np.ndarray, rel_w: np.ndarray, h: int, w: int) -> np.ndarray:
    """(h*w, h*w) decomposed relative-position bias for one head; q is (h*w, C), unscaled."""
    qg = q.reshape(h, w, -1)
    bias = np.zeros((h, w, h, w))
    for kh in range(h):
        # row offset (query row - key row) indexes rel_h at offset + h - 1
        emb = rel_h[np.arange(h) - kh + h - 1]  # (h, C) for every query row
        bias[:, :, kh, :] += np.einsum("hwc,hc->hw", qg, emb)[:, :, None]
    for kw in range(w):
        emb = rel_w[np.arange(w) - kw + w - 1]
        bias[:, :, :, kw] += np.einsum("hwc,wc->hw", qg, emb)[:, :, None]
    return bias.reshape(h * w, h * w)


def vit_attention(x: np.ndarray, sd: dict, name: str, heads: int) -> np.ndarray:
    """Self-attention over an (h, w, C) grid with relative position bias."""
    h, w, c = x.shape
    qkv = linear(x.reshape(h * w, c), sd, f"{name}.qkv")
    head_dim = c // heads
    out = np.zeros((h * w, c))
    for i in range(heads):
        q = qkv[:, i * head_dim : (i + 1) * head_dim]
        k = qkv[:, c + i * head_dim : c + (i + 1) * head_dim]
        v = qkv[:, 2 * c + i * head_dim : 2 * c + (i + 1) * head_dim]
        logits = (q / math.sqrt(head_dim)) @ k.T + rel_bias(q, sd[f"{name}.rel_pos_h"], sd[f"{name}.rel_pos_w"], h, w)
        out[:, i * head_dim : (i + 1) * head_dim] = softmax(logits) @ v
    return linear(out, sd, f"{name}.proj").reshape(h, w, c)


def vit_block(x: np.ndarray, sd: dict, name: str, heads: int, window: int) -> np.ndarray:
    """One encoder block on a (64, 64, C) grid; window 0 = global attention."""
    g, _, c = x.shape
    y = layer_norm(x, sd[f"{name}.norm1.weight"], sd[f"{name}.norm1.bias"], 1e-6)
    if window:
        n = -(-g // window)
        padded = np.zeros((n * window, n * window, c))
        padded[:g, :g] = y
        attended = np.zeros_like(padded)
        for i in range(n):
            for j in range(n):
                win = padded[i * window : (i + 1) * window, j * window : (j + 1) * window]
                attended[i * window : (i + 1) * window, j * window : (j + 1) * window] = vit_attention(
                    win, sd, f"{name}.attn", heads
                )
        y = attended[:g, :g]
    else:
        y = vit_attention(y, sd, f"{name}.attn", heads)
    x = x + y
    z = layer_norm(x, sd[f"{name}.norm2.weight"], sd[f"{name}.norm2.bias"], 1e-6)
    z = linear(gelu(linear(z, sd, f"{name}.mlp.lin1")), sd, f"{name}.mlp.lin2")
    return x + z


def conv3x3(x: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(C, H, W) -> (O, H, W), padding 1, no bias."""
    c, h, w = x.shape
    padded = np.zeros((c, h + 2, w + 2))
    padded[:, 1:-1, 1:-1] = x
    out = np.zeros((weight.shape[0], h, w))
    for dy in range(3):
        for dx in range(3):
            out += np.einsum("oc,chw->ohw", weight[:, :, dy, dx], padded[:, dy : dy + h, dx : dx + w])
    return out


def image_encoder(
    image: np.ndarray, sd: dict, heads: int, global_blocks: tuple[int, ...], window: int = 14
) -> np.ndarray:
    """(3, 1024, 1024) -> (256, 64, 64)."""
    p = 16
    g = image.shape[1] // p
    patches = image.reshape(3, g, p, g, p).transpose(1, 3, 0, 2, 4).reshape(g, g, 3 * p * p)
    weight = sd["image_encoder.patch_embed.proj.weight"].reshape(-1, 3 * p * p)
    x = patches @ weight.T + sd["image_encoder.patch_embed.proj.bias"] + sd["image_encoder.pos_embed"][0]
    depth = len({k.split(".")[2] for k in sd if k.startswith("image_encoder.blocks.")})
    for i in range(depth):
        x = vit_block(x, sd, f"image_encoder.blocks.{i}", heads, 0 if i in global_blocks else window)
    y = np.einsum("oc,hwc->ohw", sd["image_encoder.neck.0.weight"][:, :, 0, 0], x)
    y = channel_norm(y, sd["image_encoder.neck.1.weight"], sd["image_encoder.neck.1.bias"])
    y = conv3x3(y, sd["image_encoder.neck.2.weight"])
    return channel_norm(y, sd["image_encoder.neck.3.weight"], sd["image_encoder.neck.3.bias"])


# ---------------------------------------------------------------- prompts


def fourier(coords: np.ndarray, gaussian: np.ndarray) -> np.ndarray:
    """(..., 2) in [0, 1] -> (..., 2F): [sin, cos] of 2 pi (2c - 1) G."""
    proj = 2.0 * math.pi * ((2.0 * coords - 1.0) @ gaussian)
    return np.concatenate([np.sin(proj), np.cos(proj)], axis=-1)


def sparse_prompt(point: np.ndarray, sd: dict) -> np.ndarray:
    """A model-frame pixel (x, y) -> (2, 256): [encoded point + positive-point embedding, not-a-point]."""
    gaussian = sd["prompt_encoder.pe_layer.positional_encoding_gaussian_matrix"]
    enc = fourier((np.asarray(point, dtype=np.float64) + 0.5) / 1024.0, gaussian)
    return np.stack(
        [enc + sd["prompt_encoder.point_embeddings.1.weight"][0], sd["prompt_encoder.not_a_point_embed.weight"][0]]
    )


def dense_positions(sd: dict) -> np.ndarray:
    """(64*64, 256) encoding of the cell centres, row-major over (y, x)."""
    gaussian = sd["prompt_encoder.pe_layer.positional_encoding_gaussian_matrix"]
    c = (np.arange(64) + 0.5) / 64
    xs, ys = np.meshgrid(c, c)
    return fourier(np.stack([xs, ys], axis=-1), gaussian).reshape(64 * 64, -1)


# ---------------------------------------------------------------- decoders


def attention(q: np.ndarray, k: np.ndarray, v: np.ndarray, sd: dict, name: str, heads: int = 8) -> np.ndarray:
    qp, kp, vp = linear(q, sd, f"{name}.q_proj"), linear(k, sd, f"{name}.k_proj"), linear(v, sd, f"{name}.v_proj")
    d = qp.shape[1] // heads
    out = np.zeros((q.shape[0], qp.shape[1]))
    for i in range(heads):
        s = slice(i * d, (i + 1) * d)
        out[:, s] = softmax(qp[:, s] @ kp[:, s].T / math.sqrt(d)) @ vp[:, s]
    return linear(out, sd, f"{name}.out_proj")


def norm(x: np.ndarray, sd: dict, name: str) -> np.ndarray:
    return layer_norm(x, sd[f"{name}.weight"], sd[f"{name}.bias"], 1e-5)


def mlp(x: np.ndarray, sd: dict, name: str, layers: int = 3) -> np.ndarray:
    for i in range(layers):
        x = linear(x, sd, f"{name}.layers.{i}")
        if i < layers - 1:
            x = relu(x)
    return x


def two_way(
    tokens: np.ndarray, image: np.ndarray, pos: np.ndarray, sd: dict, name: str
) -> tuple[np.ndarray, np.ndarray]:
    queries, keys = tokens, image
    for layer in range(2):
        n = f"{name}.layers.{layer}"
        if layer == 0:
            queries = attention(queries, queries, queries, sd, f"{n}.self_attn")
        else:
            q = queries + tokens
            queries = queries + attention(q, q, queries, sd, f"{n}.self_attn")
        queries = norm(queries, sd, f"{n}.norm1")
        queries = norm(
            queries + attention(queries + tokens, keys + pos, keys, sd, f"{n}.cross_attn_token_to_image"),
            sd,
            f"{n}.norm2",
        )
        hidden = relu(linear(queries, sd, f"{n}.mlp.lin1"))
        queries = norm(queries + linear(hidden, sd, f"{n}.mlp.lin2"), sd, f"{n}.norm3")
        keys = norm(
            keys + attention(keys + pos, queries + tokens, queries, sd, f"{n}.cross_attn_image_to_token"),
            sd,
            f"{n}.norm4",
        )
    queries = queries + attention(queries + tokens, keys + pos, keys, sd, f"{name}.final_attn_token_to_image")
    return norm(queries, sd, f"{name}.norm_final_attn"), keys


def conv_transpose2(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Kernel 2, stride 2: (C, H, W) -> (O, 2H, 2W); weight is (C, O, 2, 2)."""
    c, h, w = x.shape
    out = np.einsum("chw,coyx->ohywx", x, weight).reshape(weight.shape[1], h, 2, w, 2)
    return out.reshape(weight.shape[1], 2 * h, 2 * w) + bias[:, None, None]


def mask_decoder(
    embedding: np.ndarray, prompt: np.ndarray, dense: np.ndarray, sd: dict, name: str, heads: tuple[str, ...] = ()
) -> tuple[np.ndarray, dict]:
    """embedding (256, 64, 64), prompt (2, 256), dense (256,) or (256, 64, 64) -> (256, 256) logits, head outputs."""
    tokens = np.concatenate([sd[f"{name}.iou_token.weight"], sd[f"{name}.mask_tokens.weight"], prompt])
    image = (embedding + (dense[:, None, None] if dense.ndim == 1 else dense)).reshape(256, -1).T
    hs, keys = two_way(tokens, image, dense_positions(sd), sd, f"{name}.transformer")
    x = keys.T.reshape(256, 64, 64)
    x = conv_transpose2(x, sd[f"{name}.output_upscaling.0.weight"], sd[f"{name}.output_upscaling.0.bias"])
    x = gelu(channel_norm(x, sd[f"{name}.output_upscaling.1.weight"], sd[f"{name}.output_upscaling.1.bias"]))
    x = gelu(conv_transpose2(x, sd[f"{name}.output_upscaling.3.weight"], sd[f"{name}.output_upscaling.3.bias"]))
    token0 = hs[1]
    hyper = mlp(token0, sd, f"{name}.output_hypernetworks_mlps.0")
    logits = np.einsum("c,chw->hw", hyper, x)
    return logits, {h: mlp(token0, sd, f"{name}.{h}") for h in heads}


def to_model_frame(low_res: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(256, 256) -> bilinear 1024x1024, top 768 rows, bilinear to `size`."""
    up = resize(low_res, (1024, 1024))[:768]
    return up if size == (768, 1024) else resize(up, size)


def forward(rgb: np.ndarray, points: np.ndarray, sd: dict, heads: int, global_blocks: tuple[int, ...]) -> dict:
    """The whole model for integer model-frame points (N, 2)."""
    embedding = image_encoder(preprocess(rgb), sd, heads, global_blocks)
    depth_low, _ = mask_decoder(embedding, sd["depth_query.weight"], np.zeros(256), sd, "depth_decoder")
    out = {"embedding": embedding, "depth": to_model_frame(depth_low, (768, 1024)), "queries": []}
    no_mask = sd["prompt_encoder.no_mask_embed.weight"][0]
    for point in points:
        prompt = sparse_prompt(point, sd)
        mask_low, props = mask_decoder(
            embedding,
            prompt,
            no_mask,
            sd,
            "mask_decoder",
            ("movable_embed", "rigid_embed", "kinematic_embed", "action_embed", "axis_embed"),
        )
        aff_low, _ = mask_decoder(embedding, prompt, no_mask, sd, "affordance_decoder")
        out["queries"].append(
            {
                "mask_logits": to_model_frame(mask_low, (768, 1024)),
                "affordance": 1.0 / (1.0 + np.exp(-to_model_frame(aff_low, (192, 256)))),
                **props,
            }
        )
    return out
