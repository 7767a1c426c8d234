"""An independent, straightforward torch implementation of the authors' training forward pass and
losses (docs/training.md), used only to check `threedoi_ros.training` term by term and gradient by
gradient. It follows the shape of their code rather than the package's: SAM's modules written
plainly from a state dict (windows padded with zeros, the relative-position bias added to the
logits, the image embedding repeated for each of the 15 query slots, padded slots decoded too,
masks upsampled to 1024 x 1024 and cropped), then each loss over the whole (B, 15, ...) batch with
the authors' selection rules.

Nothing here imports threedoi_ros.
"""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F

HEADS = {
    "movable": "movable_embed",
    "rigid": "rigid_embed",
    "articulation": "kinematic_embed",
    "action": "action_embed",
}
WEIGHTS = {
    "movable": 0.5,
    "rigid": 0.5,
    "articulation": 0.5,
    "action": 0.5,
    "mask_focal": 2.0,
    "mask_dice": 2.0,
    "affordance": 400.0,
    "axis_angle": 2.0,
    "axis_offset": 10.0,
    "depth": 1.0,
}


# ---------------------------------------------------------------- SAM's modules, plainly


def linear(x, sd, name):
    return F.linear(x, sd[f"{name}.weight"], sd[f"{name}.bias"])


def layer_norm(x, sd, name, eps):
    return F.layer_norm(x, x.shape[-1:], sd[f"{name}.weight"], sd[f"{name}.bias"], eps)


def layer_norm_2d(x, sd, name):
    """LayerNorm over the channels of (B, C, H, W), as SAM's LayerNorm2d."""
    u = x.mean(1, keepdim=True)
    s = (x - u).pow(2).mean(1, keepdim=True)
    x = (x - u) / torch.sqrt(s + 1e-6)
    return sd[f"{name}.weight"][:, None, None] * x + sd[f"{name}.bias"][:, None, None]


def mlp(x, sd, name, layers=3):
    for i in range(layers):
        x = linear(x, sd, f"{name}.layers.{i}")
        if i < layers - 1:
            x = F.relu(x)
    return x


def rel_pos(q_size, k_size, table):
    """SAM's get_rel_pos without interpolation: (q_size, k_size, C) table rows for offset q - k."""
    coords = torch.arange(q_size)[:, None] - torch.arange(k_size)[None, :] + (k_size - 1)
    return table[coords.long()]


def vit_attention(x, sd, name, heads):
    b, h, w, c = x.shape
    qkv = linear(x, sd, f"{name}.qkv").reshape(b, h * w, 3, heads, -1).permute(2, 0, 3, 1, 4)
    q, k, v = qkv.reshape(3, b * heads, h * w, -1).unbind(0)
    d = q.shape[-1]
    attn = (q * d**-0.5) @ k.transpose(-2, -1)
    r_q = q.reshape(b * heads, h, w, d)
    rel_h = torch.einsum("bhwc,hkc->bhwk", r_q, rel_pos(h, h, sd[f"{name}.rel_pos_h"]))
    rel_w = torch.einsum("bhwc,wkc->bhwk", r_q, rel_pos(w, w, sd[f"{name}.rel_pos_w"]))
    attn = (attn.view(b * heads, h, w, h, w) + rel_h[:, :, :, :, None] + rel_w[:, :, :, None, :]).view(
        b * heads, h * w, h * w
    )
    out = (attn.softmax(dim=-1) @ v).view(b, heads, h, w, d).permute(0, 2, 3, 1, 4).reshape(b, h, w, -1)
    return linear(out, sd, f"{name}.proj")


def vit_block(x, sd, name, heads, window):
    shortcut = x
    x = layer_norm(x, sd, f"{name}.norm1", 1e-6)
    if window:
        b, h, w, c = x.shape
        ph, pw = -h % window, -w % window
        x = F.pad(x, (0, 0, 0, pw, 0, ph))
        hp, wp = h + ph, w + pw
        x = (
            x.view(b, hp // window, window, wp // window, window, c)
            .permute(0, 1, 3, 2, 4, 5)
            .reshape(-1, window, window, c)
        )
        x = vit_attention(x, sd, f"{name}.attn", heads)
        x = x.view(b, hp // window, wp // window, window, window, -1).permute(0, 1, 3, 2, 4, 5).reshape(b, hp, wp, -1)
        x = x[:, :h, :w]
    else:
        x = vit_attention(x, sd, f"{name}.attn", heads)
    x = shortcut + x
    y = layer_norm(x, sd, f"{name}.norm2", 1e-6)
    return x + linear(F.gelu(linear(y, sd, f"{name}.mlp.lin1")), sd, f"{name}.mlp.lin2")


def image_encoder(image, sd, heads, global_blocks, window=14):
    """(B, 3, 1024, 1024) -> (B, 256, 64, 64)."""
    x = F.conv2d(
        image, sd["image_encoder.patch_embed.proj.weight"], sd["image_encoder.patch_embed.proj.bias"], stride=16
    )
    x = x.permute(0, 2, 3, 1) + sd["image_encoder.pos_embed"]
    depth = len({k.split(".")[2] for k in sd if k.startswith("image_encoder.blocks.")})
    for i in range(depth):
        x = vit_block(x, sd, f"image_encoder.blocks.{i}", heads, 0 if i in global_blocks else window)
    x = F.conv2d(x.permute(0, 3, 1, 2), sd["image_encoder.neck.0.weight"])
    x = layer_norm_2d(x, sd, "image_encoder.neck.1")
    x = F.conv2d(x, sd["image_encoder.neck.2.weight"], padding=1)
    return layer_norm_2d(x, sd, "image_encoder.neck.3")


def fourier(coords, sd):
    gaussian = sd["prompt_encoder.pe_layer.positional_encoding_gaussian_matrix"]
    proj = 2 * math.pi * ((2 * coords - 1) @ gaussian)
    return torch.cat([torch.sin(proj), torch.cos(proj)], dim=-1)


def sparse_prompts(points, sd):
    """(B, Q, 2) int64 model pixels -> (B * Q, 2, 256): [point + positive embedding, padding point]."""
    coords = (points.float() + 0.5) / 1024.0
    point = fourier(coords, sd) + sd["prompt_encoder.point_embeddings.1.weight"][0]
    pad = sd["prompt_encoder.not_a_point_embed.weight"][0].expand_as(point)
    return torch.stack([point, pad], dim=2).flatten(0, 1)


def dense_pe(sd):
    c = (torch.arange(64, dtype=torch.float32) + 0.5) / 64
    ys, xs = torch.meshgrid(c, c, indexing="ij")
    return fourier(torch.stack([xs, ys], dim=-1), sd).permute(2, 0, 1)[None]


def attention(q, k, v, sd, name, heads=8):
    q, k, v = linear(q, sd, f"{name}.q_proj"), linear(k, sd, f"{name}.k_proj"), linear(v, sd, f"{name}.v_proj")
    b, n, c = q.shape

    def split(x):
        return x.reshape(x.shape[0], x.shape[1], heads, -1).transpose(1, 2)

    q, k, v = split(q), split(k), split(v)
    attn = (q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])).softmax(dim=-1)
    return linear((attn @ v).transpose(1, 2).reshape(b, n, c), sd, f"{name}.out_proj")


def two_way(image, pe, tokens, sd, name):
    """image, pe (N, 4096, 256), tokens (N, T, 256) -> (tokens, image tokens)."""
    queries, keys = tokens, image
    for i in range(2):
        n = f"{name}.layers.{i}"
        if i == 0:
            queries = attention(queries, queries, queries, sd, f"{n}.self_attn")
        else:
            q = queries + tokens
            queries = queries + attention(q, q, queries, sd, f"{n}.self_attn")
        queries = layer_norm(queries, sd, f"{n}.norm1", 1e-5)
        q, k = queries + tokens, keys + pe
        queries = layer_norm(
            queries + attention(q, k, keys, sd, f"{n}.cross_attn_token_to_image"), sd, f"{n}.norm2", 1e-5
        )
        hidden = linear(F.relu(linear(queries, sd, f"{n}.mlp.lin1")), sd, f"{n}.mlp.lin2")
        queries = layer_norm(queries + hidden, sd, f"{n}.norm3", 1e-5)
        q, k = queries + tokens, keys + pe
        keys = layer_norm(keys + attention(k, q, queries, sd, f"{n}.cross_attn_image_to_token"), sd, f"{n}.norm4", 1e-5)
    q, k = queries + tokens, keys + pe
    queries = queries + attention(q, k, keys, sd, f"{name}.final_attn_token_to_image")
    return layer_norm(queries, sd, f"{name}.norm_final_attn", 1e-5), keys


def mask_decoder(embedding, dense, sparse, sd, name, heads=()):
    """SAM's MaskDecoder.predict_masks for N prompts on one image: embedding (1, 256, 64, 64) repeated
    per prompt, dense (1, 256, 64, 64), sparse (N, T, 256) -> (N, 256, 256) logits of mask output 0
    and the property heads on its token."""
    n = sparse.shape[0]
    output_tokens = torch.cat([sd[f"{name}.iou_token.weight"], sd[f"{name}.mask_tokens.weight"]])
    tokens = torch.cat([output_tokens[None].expand(n, -1, -1), sparse], dim=1)
    src = torch.repeat_interleave(embedding, n, dim=0) + dense
    pos = torch.repeat_interleave(dense_pe(sd), n, dim=0)
    hs, src = two_way(src.flatten(2).transpose(1, 2), pos.flatten(2).transpose(1, 2), tokens, sd, f"{name}.transformer")
    mask_tokens_out = hs[:, 1:5]
    x = src.transpose(1, 2).reshape(n, 256, 64, 64)
    x = F.conv_transpose2d(x, sd[f"{name}.output_upscaling.0.weight"], sd[f"{name}.output_upscaling.0.bias"], stride=2)
    x = F.gelu(layer_norm_2d(x, sd, f"{name}.output_upscaling.1"))
    x = F.gelu(
        F.conv_transpose2d(x, sd[f"{name}.output_upscaling.3.weight"], sd[f"{name}.output_upscaling.3.bias"], stride=2)
    )
    hyper = torch.stack(
        [mlp(mask_tokens_out[:, i], sd, f"{name}.output_hypernetworks_mlps.{i}") for i in range(4)], dim=1
    )
    masks = (hyper @ x.flatten(2)).view(n, 4, 256, 256)
    return masks[:, 0], {h: mlp(mask_tokens_out[:, 0], sd, f"{name}.{h}") for h in heads}


def postprocess(low_res, size):
    """(N, 256, 256) -> bilinear to 1024 x 1024, the top 768 rows, bilinear to `size`."""
    up = F.interpolate(low_res[:, None], (1024, 1024), mode="bilinear", align_corners=False)[..., :768, :1024]
    return F.interpolate(up, size, mode="bilinear", align_corners=False)[:, 0]


def forward(sd, batch, heads, global_blocks):
    """Every slot of every image, as the authors' SamTransformer.forward: masks (B, 15, 768, 1024),
    affordance (B, 15, 192, 256), depth (B, 768, 1024), head logits (B, 15, k)."""
    image = F.pad(batch["image"], (0, 0, 0, 256))
    embeddings = image_encoder(image, sd, heads, global_blocks)
    b, q = batch["keypoints"].shape[:2]
    sparse = sparse_prompts(batch["keypoints"], sd).view(b, q, 2, 256)
    no_mask = sd["prompt_encoder.no_mask_embed.weight"].reshape(1, -1, 1, 1).expand(1, -1, 64, 64)
    out = {"masks": [], "affordance": [], "depth": [], **{h: [] for h in (*HEADS, "axis")}}
    names = tuple(HEADS.values()) + ("axis_embed",)
    for i in range(b):
        emb = embeddings[i : i + 1]
        masks, props = mask_decoder(emb, no_mask, sparse[i], sd, "mask_decoder", names)
        affordance, _ = mask_decoder(emb, no_mask, sparse[i], sd, "affordance_decoder")
        depth, _ = mask_decoder(emb, torch.zeros_like(no_mask), sd["depth_query.weight"][None], sd, "depth_decoder")
        out["masks"].append(postprocess(masks, (768, 1024)))
        out["affordance"].append(postprocess(affordance, (192, 256)))
        out["depth"].append(postprocess(depth, (768, 1024))[0])
        for head, module in HEADS.items():
            out[head].append(props[module])
        out["axis"].append(props["axis_embed"])
    return {k: torch.stack(v) for k, v in out.items()}


# ---------------------------------------------------------------- the authors' losses


def sigmoid_focal_loss(inputs, targets, num, alpha, gamma=2.0):
    """DETR's segmentation.sigmoid_focal_loss: (M, P) flattened maps, mean over pixels, sum / num."""
    prob = inputs.sigmoid()
    ce = F.binary_cross_entropy_with_logits(inputs, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    loss = ce * ((1 - p_t) ** gamma)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (alpha_t * loss).mean(1).sum() / num


def dice_loss(inputs, targets, num):
    inputs = inputs.sigmoid()
    numerator = 2 * (inputs * targets).sum(1)
    denominator = inputs.sum(-1) + targets.sum(-1)
    return (1 - (numerator + 1) / (denominator + 1)).sum() / num


def axis_target(axis, center):
    """The authors' line_xyxy_to_angle about `center`: (M, 4), (M, 2) -> (M, 3) (sin 2t, cos 2t, r)."""
    p = axis - torch.cat([center, center], dim=1)
    p = p.clamp(-1, 1)
    x1, y1, x2, y2 = p.unbind(1)
    a, b, r = y1 - y2, x2 - x1, x2 * y1 - x1 * y2
    a, b = a + 1e-5, b + 1e-5
    norm = torch.sqrt(a**2 + b**2)
    a, b, r = a / norm, b / norm, r / norm
    theta = torch.atan2(b, a)
    r = torch.where(theta < 0, -r, r)
    theta = torch.where(theta < 0, theta + math.pi, theta)
    return torch.stack([torch.sin(2 * theta), torch.cos(2 * theta), r], dim=1)


def normalize_robust(x, mask):
    """MiDaS's shift-and-scale normalisation as the authors use it: (N, H, W) with NaN outside the
    mask for the median (torch.nanmedian, the lower middle value), scale with a +1 count."""
    count = mask.sum((1, 2))
    masked = torch.where(mask, x, torch.full_like(x, float("nan")))
    shift = masked.flatten(1).nanmedian(dim=1).values
    centred = x - shift[:, None, None]
    scale = (mask * centred.abs()).sum((1, 2)) / (count + 1)
    return centred / (scale[:, None, None] + 1e-6)


def scale_and_shift(pred, target, mask):
    a00 = (mask * pred * pred).sum((1, 2))
    a01 = (mask * pred).sum((1, 2))
    a11 = mask.sum((1, 2))
    b0 = (mask * pred * target).sum((1, 2))
    b1 = (mask * target).sum((1, 2))
    det = a00 * a11 - a01 * a01
    x0, x1 = torch.zeros_like(b0), torch.zeros_like(b1)
    ok = det != 0
    x0 = torch.where(ok, (a11 * b0 - a01 * b1) / (det + 1e-6), x0)
    x1 = torch.where(ok, (-a01 * b0 + a00 * b1) / (det + 1e-6), x1)
    return x0, x1


def gradient_loss_image_based(pred, target, mask):
    m = mask.float()
    diff = m * (pred - target)
    grad_x = (diff[:, :, 1:] - diff[:, :, :-1]).abs() * m[:, :, 1:] * m[:, :, :-1]
    grad_y = (diff[:, 1:, :] - diff[:, :-1, :]).abs() * m[:, 1:, :] * m[:, :-1, :]
    image_loss = grad_x.sum((1, 2)) + grad_y.sum((1, 2))
    count = m.sum((1, 2))
    image_loss = torch.where(count > 0, image_loss / count.clamp(min=1), image_loss)
    return image_loss.mean()


def midas_loss(pred, gt):
    """MidasLoss(alpha=0.1, scales=4, reduction='image-based') on (N, H, W), as the authors call it."""
    mask = gt > 1e-8
    p, g = normalize_robust(pred, mask), normalize_robust(gt, mask)
    ssi = (mask * (p - g).abs()).sum() / mask.sum()
    inv_pred, inv_gt = 1 / (pred + 1e-6), 1 / (gt + 1e-6)
    scale, shift = scale_and_shift(inv_pred, inv_gt, mask.float())
    fitted = scale[:, None, None] * inv_pred + shift[:, None, None]
    grad = sum(
        gradient_loss_image_based(fitted[:, ::s, ::s], inv_gt[:, ::s, ::s], mask[:, ::s, ::s]) for s in (1, 2, 4, 8)
    )
    return ssi + 0.1 * grad


def losses(out, batch):
    """sam_transformer.py's loss block on the whole (B, 15) batch, padded slots included until selected."""
    terms = {}
    for head in HEADS:
        loss = F.cross_entropy(out[head].permute(0, 2, 1), batch[head], ignore_index=-100)
        terms[head] = torch.zeros(()) if torch.isnan(loss) else loss
    gt_masks = batch["masks"].float()
    keep = gt_masks.flatten(2).sum(-1) > 10
    n = keep.sum()
    pred = out["masks"][keep].flatten(1)
    target = gt_masks[keep].flatten(1)
    terms["mask_focal"] = sigmoid_focal_loss(pred, target, n, 0.25) if n else torch.zeros(())
    terms["mask_dice"] = dice_loss(pred, target, n) if n else torch.zeros(())
    aff = batch["affordance"][..., 0] > -0.5
    n = aff.sum()
    terms["affordance"] = (
        sigmoid_focal_loss(out["affordance"][aff].flatten(1), batch["affordance_map"][aff].flatten(1), n, 0.95)
        if n
        else torch.zeros(())
    )
    axis = batch["axis"][..., 0] > 0.0
    n = axis.sum()
    if n:
        box = batch["bbox"][axis]
        center = torch.stack([(box[:, 0] + box[:, 2]) / 2, (box[:, 1] + box[:, 3]) / 2], dim=1)
        target = axis_target(batch["axis"][axis], center)
        pred = out["axis"][axis]
        unit = F.normalize(pred[:, :2], p=2, dim=1)
        terms["axis_angle"] = (unit - target[:, :2]).abs().sum() / n
        terms["axis_offset"] = (pred[:, 2] - target[:, 2]).abs().sum() / n
    else:
        terms["axis_angle"] = terms["axis_offset"] = torch.zeros(())
    depth = batch["depth"][:, 0, 0] > 0
    terms["depth"] = (
        midas_loss(out["depth"][depth].clamp(0, 1), batch["depth"][depth]) if depth.any() else torch.zeros(())
    )
    terms["total"] = sum(WEIGHTS[k] * v for k, v in terms.items())
    return terms
