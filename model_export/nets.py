"""Net_coords and Net_conf (DSM, CVPR 2021, supplementary + reference-code notes), sized for a CPU.

Net_coords (one per pyramid level): a per-cell residual MLP (1x1 convolutions with bottlenecks) over
the sorted cost-coordinate volume predicts a first coordinate as a residual on the best-ranked
candidate (zero-initialised, so an untrained head equals top-1); a small dense block of 3x3
convolutions over [reduced query feature, MLP feature, previous estimate, first prediction] adds
spatial context and predicts a correction. Widths are smaller than the paper's (128 instead of 256
hidden, growth 16) so a 60x80 level costs ~0.7 GMAC and a query stays under 0.5 s on two cores.

Net_conf: per-cell coordinates + pixel position (the paper's 5 inputs) plus the K sorted
correlations (our addition: how peaked the matching was is the best cheap evidence of a wrong cell),
then bottleneck blocks with 3x3 middle convolutions and context normalisation (instance norm over
the cells, as in "learning to find good correspondences") and a sigmoid.

The tensor contract is written down in ``pipeline/heads.py``.
"""
from __future__ import annotations

import torch
from torch import nn

K = 16
FEAT = 64


class Bottleneck(nn.Module):
    def __init__(self, ch: int, mid: int, k: int = 1, norm: bool = False):
        super().__init__()
        layers = [nn.Conv2d(ch, mid, 1), nn.ReLU(inplace=True),
                  nn.Conv2d(mid, mid, k, padding=k // 2), nn.ReLU(inplace=True), nn.Conv2d(mid, ch, 1)]
        if norm:
            layers = [nn.InstanceNorm2d(ch), *layers]
        self.body = nn.Sequential(*layers)

    def forward(self, x):
        return torch.relu(x + self.body(x))


class CoordHead(nn.Module):
    def __init__(self, k: int = K, hidden: int = 128, blocks: int = 3, growth: int = 16, dense_layers: int = 5):
        super().__init__()
        self.mlp = nn.Sequential(nn.Conv2d(4 * k, hidden, 1), nn.ReLU(inplace=True),
                                 *[Bottleneck(hidden, hidden // 2) for _ in range(blocks)])
        self.k = k
        self.mlp_out = nn.Conv2d(hidden, 3, 1)
        self.reduce_mlp = nn.Conv2d(hidden, 32, 1)
        self.reduce_query = nn.Conv2d(FEAT, 32, 1)
        ch = 32 + 32 + 3 + 3
        self.dense = nn.ModuleList()
        for _ in range(dense_layers):
            self.dense.append(nn.Sequential(nn.Conv2d(ch, growth, 3, padding=1), nn.ReLU(inplace=True)))
            ch += growth
        self.out = nn.Conv2d(ch, 3, 1)
        for last in (self.mlp_out, self.out):
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)

    def forward(self, volume, query, prev):
        h = self.mlp(volume)
        # residual on the best-ranked candidate (channels K..K+2 of the volume): at initialisation the
        # head *is* top-1, so training can only learn to do better than the sorted cost volume's peak
        first = volume[:, self.k:self.k + 3] + self.mlp_out(h)
        x = torch.cat([torch.relu(self.reduce_query(query)), torch.relu(self.reduce_mlp(h)), prev, first], 1)
        for layer in self.dense:
            x = torch.cat([x, layer(x)], 1)
        return first + self.out(x), first


class ConfHead(nn.Module):
    def __init__(self, k: int = K, width: int = 64, blocks: int = 6):
        super().__init__()
        self.inp = nn.Conv2d(3 + 2 + k, width, 1)
        self.blocks = nn.Sequential(*[Bottleneck(width, width // 4, k=3, norm=True) for _ in range(blocks)])
        self.out = nn.Conv2d(width, 1, 1)

    def forward(self, coords, pixels, corr):
        x = torch.relu(self.inp(torch.cat([coords, pixels, corr], 1)))
        return torch.sigmoid(self.out(self.blocks(x)))


class Heads(nn.Module):
    """All heads of one model, so a checkpoint is one state dict."""

    def __init__(self, levels: int = 3, k: int = K):
        super().__init__()
        self.coords = nn.ModuleList([CoordHead(k) for _ in range(levels)])
        self.conf = ConfHead(k)


class _CoordExport(nn.Module):
    def __init__(self, head: CoordHead):
        super().__init__()
        self.head = head

    def forward(self, volume, query, prev):
        return self.head(volume, query, prev)[0]


def export_onnx(heads: Heads, folder, opset: int = 17) -> list:
    """Write coords_l{level}.onnx and conf.onnx with dynamic height/width; returns the paths."""
    from pathlib import Path

    folder = Path(folder)
    heads = heads.eval()
    paths = []
    dyn = {0: "batch", 2: "h", 3: "w"}
    for level, head in enumerate(heads.coords):
        h, w = 15 * 2 ** level, 20 * 2 ** level
        args = (torch.zeros(1, 4 * K, h, w), torch.zeros(1, FEAT, h, w), torch.zeros(1, 3, h, w))
        p = folder / f"coords_l{level}.onnx"
        torch.onnx.export(_CoordExport(head), args, str(p), input_names=["volume", "query", "prev"],
                          output_names=["pred"], dynamic_axes={n: dyn for n in ("volume", "query", "prev", "pred")},
                          opset_version=opset, dynamo=False)
        paths.append(p)
    args = (torch.zeros(1, 3, 60, 80), torch.zeros(1, 2, 60, 80), torch.zeros(1, K, 60, 80))
    p = folder / "conf.onnx"
    torch.onnx.export(heads.conf, args, str(p), input_names=["coords", "pixels", "corr"], output_names=["conf"],
                      dynamic_axes={n: dyn for n in ("coords", "pixels", "corr", "conf")},
                      opset_version=opset, dynamo=False)
    paths.append(p)
    return paths
