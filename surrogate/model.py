"""A batched ensemble of MLPs in one torch module: every member in one forward pass.

Each member is an MLP whose last layer gives a mean and a log-variance per output (trained by
Gaussian negative log-likelihood). Member weights are stacked tensors (members, fan_in, fan_out),
so a layer of all members is one batched matrix product (torch.baddbmm) and a batch of queries
costs one forward pass of the module.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import nn

from surrogate.predictor import (  # the squashing of the log-variance head, shared with inference
    LOG_VAR_MAX,
    LOG_VAR_MIN,
)

__all__ = ["EnsembleConfig", "MLPEnsemble", "resolve_device"]

MAX_WIDTH = 128  # batched queries must stay fast (issue 8)
MIN_MEMBERS = 5


def resolve_device(device: str) -> torch.device:
    """torch device for "auto" (CUDA when available, else CPU), "cpu" or "cuda[:k]"."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cpu" or device.startswith("cuda"):
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device = {device!r} is not allowed: CUDA is not available here; use 'auto' or 'cpu'")
        return torch.device(device)
    raise ValueError(f"device = {device!r} is not allowed: expected 'auto', 'cpu' or 'cuda[:k]'")


@dataclass(frozen=True)
class EnsembleConfig:
    """Shape of the ensemble: ``inputs`` and ``outputs`` per design, ``members`` >= 5 MLPs of
    ``depth`` hidden layers of ``width`` <= 128 units (SiLU)."""

    inputs: int
    outputs: int
    members: int = 5
    width: int = 64
    depth: int = 2

    def __post_init__(self) -> None:
        if self.members < MIN_MEMBERS:
            raise ValueError(f"members = {self.members!r} is not allowed: expected >= {MIN_MEMBERS}")
        if not 1 <= self.width <= MAX_WIDTH:
            raise ValueError(f"width = {self.width!r} is not allowed: expected 1..{MAX_WIDTH}")
        if self.depth < 1:
            raise ValueError(f"depth = {self.depth!r} is not allowed: expected >= 1")
        if self.inputs < 1 or self.outputs < 1:
            raise ValueError(f"inputs = {self.inputs!r}, outputs = {self.outputs!r}: both must be >= 1")


class MLPEnsemble(nn.Module):
    """``members`` MLPs as stacked weights; forward gives per-member mean and log-variance.

    Built with a seed, the initial weights are the same on every machine and device (they are
    drawn on the CPU by a private generator, then moved).
    """

    def __init__(self, config: EnsembleConfig, seed: int = 0) -> None:
        super().__init__()
        self.config = config
        generator = torch.Generator().manual_seed(seed)
        sizes = [config.inputs, *[config.width] * config.depth, 2 * config.outputs]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            # nn.Linear's default init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn independently per member
            bound = 1.0 / math.sqrt(fan_in)
            shape = (config.members, fan_in, fan_out)
            self.weights.append(nn.Parameter((torch.rand(shape, generator=generator) * 2 - 1) * bound))
            self.biases.append(
                nn.Parameter((torch.rand((config.members, 1, fan_out), generator=generator) * 2 - 1) * bound)
            )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Scaled inputs (n, inputs), the same for all members, or (members, n, inputs), one batch
        each, -> mean and log-variance (members, n, outputs) in standardised output units."""
        members = self.config.members
        h = x.unsqueeze(0).expand(members, -1, -1) if x.dim() == 2 else x
        last = len(self.weights) - 1
        for k, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(bias, h, weight)
            if k < last:
                h = nn.functional.silu(h)
        mean, raw = h.split(self.config.outputs, dim=-1)
        log_var = LOG_VAR_MIN + (LOG_VAR_MAX - LOG_VAR_MIN) * torch.sigmoid(raw)
        return mean, log_var

    def forward_with_gradient(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`forward`'s mean and log-variance, and the mean's gradient with respect to the
        inputs (members, n, outputs, inputs), differentiable in the weights (Sobolev training).

        Forward mode: every input direction's tangent is carried through the layers beside the
        activations (a layer's tangent is the previous one times its weight, scaled by the
        activation's slope), one batched product per layer for all directions, where reverse mode
        would need one backward pass per output.
        """
        members, inputs = self.config.members, self.config.inputs
        h = x.unsqueeze(0).expand(members, -1, -1) if x.dim() == 2 else x
        rows = h.shape[1]
        # tangent (members, rows * inputs, features): row r's derivative along input i at r * inputs + i
        tangent = torch.eye(inputs, dtype=h.dtype, device=h.device).repeat(rows, 1).expand(members, -1, -1)
        last = len(self.weights) - 1
        for k, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(bias, h, weight)
            tangent = torch.bmm(tangent, weight)
            if k < last:
                sigmoid = torch.sigmoid(h)
                slope = sigmoid * (1 + h * (1 - sigmoid))  # d silu(h) / dh
                tangent = tangent * slope.repeat_interleave(inputs, dim=1)
                h = h * sigmoid
        mean, raw = h.split(self.config.outputs, dim=-1)
        log_var = LOG_VAR_MIN + (LOG_VAR_MAX - LOG_VAR_MIN) * torch.sigmoid(raw)
        gradient = tangent[..., : self.config.outputs].reshape(members, rows, inputs, -1).transpose(2, 3)
        return mean, log_var, gradient

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mixture mean and standard deviation (n, outputs) of the members at scaled inputs (n, inputs).

        The mixture variance is the members' mean variance (aleatoric) plus the variance of their
        means (epistemic).
        """
        mean, log_var = self(x)
        mixture_mean = mean.mean(dim=0)
        variance = log_var.exp().mean(dim=0) + mean.var(dim=0, unbiased=False)
        return mixture_mean, variance.sqrt()

    def cpu_state(self) -> dict[str, torch.Tensor]:
        """The state dict with every tensor on the CPU (what is saved, whatever device trained it)."""
        return {name: tensor.detach().cpu().clone() for name, tensor in self.state_dict().items()}
