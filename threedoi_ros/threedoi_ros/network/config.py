"""Architecture configurations: ViT-B (the released checkpoint) and a tiny one for tests."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EncoderConfig:
    """Shape of the SAM ViT image encoder; everything after the neck is fixed at 256 channels."""

    name: str
    embed_dim: int
    depth: int
    num_heads: int
    global_attn_indexes: tuple[int, ...]
    window_size: int = 14
    patch_size: int = 16
    img_size: int = 1024
    mlp_ratio: float = 4.0
    out_chans: int = 256

    @property
    def grid_size(self) -> int:
        return self.img_size // self.patch_size


VIT_B = EncoderConfig(name="vit_b", embed_dim=768, depth=12, num_heads=12, global_attn_indexes=(2, 5, 8, 11))

# Same module tree and key names as ViT-B, two blocks (one windowed, one global) of width 64:
# small enough that a forward pass takes well under a second, so unit tests can run the real code.
TINY = EncoderConfig(name="tiny", embed_dim=64, depth=2, num_heads=2, global_attn_indexes=(1,))

CONFIGS: dict[str, EncoderConfig] = {c.name: c for c in (VIT_B, TINY)}

# Fixed by the released model: the model frame, the prompt/decoder width and the head sizes.
MODEL_HEIGHT = 768
MODEL_WIDTH = 1024
DECODER_DIM = 256
LOW_RES = 256
# The low-res rows that reach the model frame: its 768 of the 1024 upsampled rows read low-res rows
# 0..192 (the last through bilinear interpolation); the rows below are the padding under the image.
LOW_RES_ROWS_USED = MODEL_HEIGHT * LOW_RES // MODEL_WIDTH + 1
AFFORDANCE_HEIGHT = 192
AFFORDANCE_WIDTH = 256
