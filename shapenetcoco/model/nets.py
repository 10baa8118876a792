"""SegNet with skip connections, and the permutation-equivariant multi-view network.

``SegNet``: a VGG16-BN-like encoder (blocks of 2, 2, 3, 3, 3 conv3x3-BN-ReLU
with 64, 128, 256, 512, 512 channels, times ``width``), each block ending in a
2x2 max pool whose indices the mirrored decoder uses to unpool; every decoder
block concatenates the unpooled features with the encoder block's features of
the same resolution (skip connection) before its convolutions. The last
decoder block ends in a 3x3 convolution to the 11 output channels (raw:
NOCS and peeled colour as values, masks as logits; initialised near 0.5 and
p = 0.5). Pools use ``ceil_mode``,
so any size from 32x24 up works.

``MultiViewSegNet``: the same weights for every view; after each encoder block
and each decoder block but the last, the mean over the views of the feature
map is subtracted (the paper's average pool-subtract; the non-linearity is the
next block's). Permuting the views permutes the outputs, any number of views.
Options for ablations (docs/experiments/table2.md): ``pe="scaled"`` subtracts a
learned per-channel fraction of the mean, ``pe="none"`` mixes nothing, and
``pe_at`` picks the mix points.
Its batch normalisation uses the statistics of each set of views, in training
and at test time alike (``SetBatchNorm2d``): with one set per batch, as the
paper trains, that is exactly BatchNorm's training behaviour, while running
averages over many different sets match no single set (measured on the cars
experiment: validation loss 0.257 with running averages, 0.174 with the set's
own statistics, the same weights).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

VGG16 = ((64, 2), (128, 2), (256, 3), (512, 3), (512, 3))


class SetBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d normalising every set of ``views`` consecutive images by that set's own
    per-channel mean and (biased) variance, in training and evaluation alike; plain
    BatchNorm2d while ``views`` is None. Running statistics are neither used nor updated
    in set mode (the state dict stays BatchNorm2d's)."""

    views: int | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.views is None:
            return super().forward(x)
        n, c, h, w = x.shape
        s = x.reshape(n // self.views, self.views, c, h, w)
        mean = s.mean(dim=(1, 3, 4), keepdim=True)
        var = s.var(dim=(1, 3, 4), keepdim=True, unbiased=False)
        y = (s - mean) / torch.sqrt(var + self.eps)
        y = y * self.weight.view(1, 1, c, 1, 1) + self.bias.view(1, 1, c, 1, 1)
        return y.reshape(n, c, h, w)


def conv_bn_relu(cin: int, cout: int, norm=nn.BatchNorm2d) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), norm(cout),
                         nn.ReLU(inplace=True))


def widths(width: float, config=VGG16) -> list[int]:
    return [max(2, int(round(c * width))) for c, _ in config]


class SegNet(nn.Module):
    """(N, 3, H, W) in [0, 1] -> (N, 11, H, W)."""

    def __init__(self, in_channels: int = 3, out_channels: int = 11, width: float = 1.0, config=VGG16,
                 norm=nn.BatchNorm2d):
        super().__init__()
        chans = widths(width, config)
        counts = [n for _, n in config]
        self.encoder = nn.ModuleList()
        cin = in_channels
        for c, n in zip(chans, counts):
            self.encoder.append(nn.Sequential(*[conv_bn_relu(cin if j == 0 else c, c, norm) for j in range(n)]))
            cin = c
        self.pool = nn.MaxPool2d(2, 2, return_indices=True, ceil_mode=True)
        self.unpool = nn.MaxUnpool2d(2, 2)
        self.decoder = nn.ModuleList()
        for k in reversed(range(len(chans))):
            c, n = chans[k], counts[k]
            cout = chans[k - 1] if k > 0 else chans[0]
            layers = [conv_bn_relu(2 * c if j == 0 else c, c if j < n - 1 else cout, norm) for j in range(n)]
            if k == 0:
                layers.append(nn.Conv2d(cout, out_channels, 3, padding=1))
            self.decoder.append(nn.Sequential(*layers))
        head = self.decoder[-1][-1]
        with torch.no_grad():       # start near the middle of the NOCS cube, masks at p = 0.5
            head.weight.mul_(0.1)
            head.bias.fill_(0.5)
            if out_channels == 11:
                head.bias[[3, 7]] = 0.0
        self.width = width
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor, mix: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
        """``mix`` (if given) is applied after every block but the last decoder block."""
        mix = mix or (lambda f: f)
        x = x - 0.5
        stack = []
        for block in self.encoder:
            skip = block(x)
            x, idx = self.pool(skip)
            stack.append((skip, idx))
            x = mix(x)
        last = len(self.decoder) - 1
        for j, block in enumerate(self.decoder):
            skip, idx = stack.pop()
            x = self.unpool(x, idx, output_size=skip.shape[-2:])
            x = block(torch.cat([x, skip], dim=1))
            if j < last:
                x = mix(x)
        return x


def pool_subtract(features: torch.Tensor, batch: int, views: int, alpha: torch.Tensor | None = None) -> torch.Tensor:
    """(B*V, C, h, w) -> the same minus the mean over the V views of each set (times
    ``alpha`` (C,) per channel, if given)."""
    f = features.reshape(batch, views, *features.shape[1:])
    mean = f.mean(dim=1, keepdim=True)
    if alpha is not None:
        mean = mean * alpha.view(1, 1, -1, 1, 1)
    return (f - mean).reshape(features.shape)


PE_KINDS = ("subtract", "scaled", "none")
PE_PLACES = ("all", "encoder", "decoder", "bottleneck")


def pe_sites(place: str, blocks: int = 5) -> list[int]:
    """Indices of the mix points of ``SegNet.forward`` (0..blocks-1: after encoder
    block k; blocks..2*blocks-2: after decoder block j) where the views are mixed.
    ``all`` (the paper, SetSegNet): every one; ``encoder`` / ``decoder``: only those;
    ``bottleneck``: after the last encoder block and the first decoder block."""
    if place == "all":
        return list(range(2 * blocks - 1))
    if place == "encoder":
        return list(range(blocks))
    if place == "decoder":
        return list(range(blocks, 2 * blocks - 1))
    if place == "bottleneck":
        return [blocks - 1, blocks]
    raise ValueError(f"pe_at must be one of {', '.join(PE_PLACES)}, got {place!r}")


class MultiViewSegNet(nn.Module):
    """(B, V, 3, H, W) -> (B, V, 11, H, W), permutation equivariant in V, any V >= 1.

    ``pe``: ``subtract`` (the paper: f - mean over the views), ``scaled`` (f - alpha * mean,
    alpha learned per channel and layer, starting at ``alpha_init``: 1 is the paper's layer,
    0 the single-view network), ``none`` (no exchange: the single-view network with set
    normalisation, a control). ``pe_at``: where (``pe_sites``)."""

    def __init__(self, in_channels: int = 3, out_channels: int = 11, width: float = 1.0, config=VGG16,
                 set_norm: bool = True, pe: str = "subtract", pe_at: str = "all", alpha_init: float = 1.0):
        super().__init__()
        if pe not in PE_KINDS:
            raise ValueError(f"pe must be one of {', '.join(PE_KINDS)}, got {pe!r}")
        self.net = SegNet(in_channels, out_channels, width, config,
                          norm=SetBatchNorm2d if set_norm else nn.BatchNorm2d)
        self.set_norm = set_norm
        self.width = width
        self.out_channels = out_channels
        self.pe = pe
        self.pe_at = pe_at
        n = len(config)
        self.sites = set(pe_sites(pe_at, n)) if pe != "none" else set()
        chans = widths(width, config)
        # channels at each mix point: encoder block k -> chans[k]; decoder block j (k = n-1-j) -> chans[k-1]
        site_chans = chans + [chans[n - 2 - j] for j in range(n - 1)]
        if pe == "scaled":
            self.alpha = nn.ParameterList([nn.Parameter(torch.full((site_chans[i],), float(alpha_init)))
                                           for i in range(2 * n - 1)])
        else:
            self.alpha = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 5:
            raise ValueError(f"expected (B, V, C, H, W), got shape {tuple(x.shape)}")
        b, v = x.shape[:2]
        norms = [m for m in self.net.modules() if isinstance(m, SetBatchNorm2d)]
        for m in norms:
            m.views = v
        calls = [0]     # mix points in SegNet.forward order (pe_sites)

        def mix(f: torch.Tensor) -> torch.Tensor:
            i = calls[0]
            calls[0] += 1
            if i not in self.sites:
                return f
            return pool_subtract(f, b, v, self.alpha[i] if self.alpha is not None else None)

        try:
            y = self.net(x.reshape(b * v, *x.shape[2:]), mix=mix)
        finally:
            for m in norms:
                m.views = None
        return y.reshape(b, v, *y.shape[1:])


def build(mode: str, width: float, set_norm: bool = True, pe: str = "subtract", pe_at: str = "all",
          alpha_init: float = 1.0) -> nn.Module:
    """``single`` -> SegNet, ``multi`` -> MultiViewSegNet (with its options)."""
    if mode == "single":
        return SegNet(width=width)
    if mode == "multi":
        return MultiViewSegNet(width=width, set_norm=set_norm, pe=pe, pe_at=pe_at, alpha_init=alpha_init)
    raise ValueError(f"mode must be single or multi, got {mode!r}")


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
