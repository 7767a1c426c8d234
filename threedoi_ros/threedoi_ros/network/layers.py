"""Small building blocks shared by the encoder and the decoders (SAM's `common.py`)."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class LayerNorm2d(nn.Module):
    """LayerNorm over the channel axis of an NCHW tensor (SAM's neck and upscaling use it)."""

    def __init__(self, num_channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.promote_types(x.dtype, torch.float32))  # statistics in at least float32
        mean = x.mean(1, keepdim=True)
        var = (x - mean).pow(2).mean(1, keepdim=True)
        x = (x - mean) / torch.sqrt(var + self.eps)
        return self.weight[:, None, None] * x + self.bias[:, None, None]

    def channels_last(self, x: torch.Tensor) -> torch.Tensor:
        """The same normalisation of channels-last (..., C) tokens, in the weights' dtype: one
        layer norm over the last axis instead of the seven elementwise passes above."""
        return F.layer_norm(x.to(self.weight.dtype), self.weight.shape, self.weight, self.bias, self.eps)


# oneDNN's names for the activations it can run as the epilogue of a matrix product
_EPILOGUES = {nn.GELU: ("gelu", "none"), nn.ReLU: ("relu", "")}


def _onednn_bf16_linear() -> bool:
    """oneDNN's fused linear exists in this torch build and runs bf16 natively on this CPU
    (elsewhere torch's own linear is the safe choice)."""
    ops = torch.ops.mkldnn
    if not (
        torch.backends.mkldnn.is_available()
        and hasattr(ops, "_linear_pointwise")
        and hasattr(ops, "_is_mkldnn_bf16_supported")
    ):
        return False
    return bool(ops._is_mkldnn_bf16_supported())


_HAS_ONEDNN_LINEAR = _onednn_bf16_linear()


def records_grad(*tensors: torch.Tensor | None) -> bool:
    """Whether autograd records an op on `tensors`: grad mode is on and one of them requires grad.

    The inference-only shortcuts (oneDNN's fused products, `out=` and in-place writes, caches that
    hold no graph) are taken only where this is False, so that training differentiates the plain
    formulation."""
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def linear(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    act: nn.Module | None = None,
    residual: torch.Tensor | None = None,
    fuse_float32: bool = False,
) -> torch.Tensor:
    """act(x W^T + b), plus `residual` when given, in the weight's dtype, for a (out, in) weight
    as nn.Linear stores it.

    On the CPU in bf16 this is one oneDNN call with the bias and the activation (or the residual
    sum) in its epilogue, where torch's linear first copies the bias into every output row and
    makes another pass over the output for each of the activation and the sum. `fuse_float32`
    takes the same call in float32: for the decoders' small upscaling products it gives torch's
    bits, faster; for the encoder's large products it is slower, hence a choice per call. oneDNN's
    fused op has no autograd formula, so under autograd (`records_grad`) torch's ops run instead.
    """
    x = x.to(weight.dtype)
    fusable = x.dtype == torch.bfloat16 or (fuse_float32 and x.dtype == torch.float32)
    fusable = fusable and not records_grad(x, weight, bias, residual)
    if x.device.type == "cpu" and fusable and _HAS_ONEDNN_LINEAR and (act is None or type(act) in _EPILOGUES):
        if residual is not None and act is None:
            return torch.ops.mkldnn._linear_pointwise.binary(x, residual.to(x.dtype), weight, bias, "add")
        if residual is None:
            attr, algorithm = _EPILOGUES[type(act)] if act is not None else ("none", "")
            return torch.ops.mkldnn._linear_pointwise(x, weight, bias, attr, [], algorithm)
    y = F.linear(x, weight, bias)
    y = y if act is None else act(y)
    return y if residual is None else residual + y


class MLPBlock(nn.Module):
    """Two linear layers with an activation between them (`lin1`, `lin2` in the state dict)."""

    def __init__(self, embedding_dim: int, mlp_dim: int, act: type[nn.Module]) -> None:
        super().__init__()
        self.lin1 = nn.Linear(embedding_dim, mlp_dim)
        self.lin2 = nn.Linear(mlp_dim, embedding_dim)
        self.act = act()

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        """The MLP's output, plus `residual` when given (summed in the last product's epilogue)."""
        return linear(
            linear(x, self.lin1.weight, self.lin1.bias, self.act), self.lin2.weight, self.lin2.bias, residual=residual
        )


class MLP(nn.Module):
    """`num_layers` linear layers with ReLU between them: the hypernetworks and the property heads."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int) -> None:
        super().__init__()
        dims_in = [input_dim] + [hidden_dim] * (num_layers - 1)
        dims_out = [hidden_dim] * (num_layers - 1) + [output_dim]
        self.layers = nn.ModuleList(nn.Linear(n, k) for n, k in zip(dims_in, dims_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < last:
                x = F.relu(x)
        return x
