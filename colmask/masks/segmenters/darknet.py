"""Darknet ``.cfg`` + ``.weights`` files read into a PyTorch module (YOLOv3 / YOLOv3-tiny).

OpenCV 5 removed ``cv2.dnn.readNetFromDarknet``, and the official YOLOv3 weights exist
only in Darknet's format, so the core reads them itself: the layer types that YOLOv3
and YOLOv3-tiny use (``convolutional``, ``maxpool``, ``route``, ``shortcut``,
``upsample``, ``yolo``) are built as Darknet computes them; any other type is refused
by name. Weights are read in Darknet's order (per convolution: biases, then BN scales,
means and variances when it has batch norm, then the kernel), and a file that holds
more or fewer numbers than the cfg needs is refused, as a truncated download would be.

``DarknetModel(x)`` takes ``[B x 3 x H x W]`` float RGB in [0, 1] (H, W multiples of
32) and returns ``[B x N x (5 + C)]``: box centre and size in input px, objectness and
the C class probabilities, one row per anchor and cell of every ``yolo`` layer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from colmask.errors import ColmaskError

LAYER_TYPES = ("net", "convolutional", "maxpool", "route", "shortcut", "upsample", "yolo")


@dataclass
class Section:
    """One ``[type]`` block of a cfg file and its ``key=value`` lines."""

    type: str
    options: dict[str, str] = field(default_factory=dict)

    def int(self, key: str, default: int | None = None) -> int:
        return int(self.options[key]) if key in self.options else _need(self, key, default)

    def float(self, key: str, default: float) -> float:
        return float(self.options.get(key, default))

    def ints(self, key: str) -> list[int]:
        return [int(v) for v in self.options[key].split(",") if v.strip()]


def _need(section: Section, key: str, default):
    if default is None:
        raise ColmaskError(f"darknet cfg: [{section.type}] has no {key}=")
    return default


def parse_cfg(path: Path) -> list[Section]:
    """The sections of a Darknet cfg file, ``[net]`` first."""
    sections: list[Section] = []
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ColmaskError(f"cannot read darknet cfg {path}: {exc}") from exc
    for number, raw in enumerate(lines, 1):
        line = raw.split("#")[0].strip()
        if not line:
            continue
        if line.startswith("[") and line.endswith("]"):
            sections.append(Section(line[1:-1].strip().lower()))
        elif "=" in line and sections:
            key, value = line.split("=", 1)
            sections[-1].options[key.strip()] = value.strip()
        else:
            raise ColmaskError(f"darknet cfg {path}:{number}: not a [section] or key=value line")
    if not sections or sections[0].type not in ("net", "network"):
        raise ColmaskError(f"{path} is not a darknet cfg (it must start with [net])")
    for section in sections[1:]:
        if section.type not in LAYER_TYPES:
            raise ColmaskError(f"darknet cfg {path}: layer [{section.type}] is not supported "
                               f"(supported: {', '.join(LAYER_TYPES[1:])})")
    return sections


class YoloHead(nn.Module):
    """Decodes one ``yolo`` layer's raw map into rows of (cx, cy, w, h px, obj, classes)."""

    def __init__(self, anchors: list[tuple[float, float]], classes: int, scale_xy: float):
        super().__init__()
        self.register_buffer("anchors", torch.tensor(anchors, dtype=torch.float32))
        self.classes, self.scale_xy = classes, scale_xy

    def forward(self, x: torch.Tensor, input_hw: tuple[int, int]) -> torch.Tensor:
        b, _, h, w = x.shape
        a = self.anchors.shape[0]
        x = x.view(b, a, 5 + self.classes, h, w).permute(0, 1, 3, 4, 2)
        gy, gx = torch.meshgrid(torch.arange(h, dtype=x.dtype), torch.arange(w, dtype=x.dtype),
                                indexing="ij")
        s = self.scale_xy
        xy = torch.sigmoid(x[..., :2]) * s - (s - 1) / 2
        cx = (xy[..., 0] + gx) * (input_hw[1] / w)
        cy = (xy[..., 1] + gy) * (input_hw[0] / h)
        wh = torch.exp(x[..., 2:4]) * self.anchors.view(1, a, 1, 1, 2)
        rest = torch.sigmoid(x[..., 4:])
        out = torch.cat([cx[..., None], cy[..., None], wh, rest], dim=-1)
        return out.reshape(b, -1, 5 + self.classes)


class DarknetModel(nn.Module):
    """The network a cfg describes; ``load_weights`` fills it from a ``.weights`` file."""

    def __init__(self, sections: list[Section]) -> None:
        super().__init__()
        net, layers = sections[0], sections[1:]
        self.input_hw = (net.int("height", 416), net.int("width", 416))
        self.layers = layers
        self.modules_ = nn.ModuleList()
        channels: list[int] = []
        c = net.int("channels", 3)
        self.classes = 0
        for index, layer in enumerate(layers):
            module: nn.Module = nn.Identity()
            if layer.type == "convolutional":
                size, filters = layer.int("size"), layer.int("filters")
                pad = size // 2 if layer.int("pad", 0) else layer.int("padding", 0)
                bn = bool(layer.int("batch_normalize", 0))
                act = layer.options.get("activation", "linear")
                if act not in ("leaky", "linear"):
                    raise ColmaskError(f"darknet cfg: activation {act!r} is not supported "
                                       "(leaky, linear)")
                module = nn.Sequential()
                module.add_module("conv", nn.Conv2d(c, filters, size, layer.int("stride", 1),
                                                    pad, bias=not bn))
                if bn:
                    module.add_module("bn", nn.BatchNorm2d(filters, eps=1e-5))
                if act == "leaky":
                    module.add_module("act", nn.LeakyReLU(0.1))
                c = filters
            elif layer.type == "route":
                sources = [i if i >= 0 else index + i for i in layer.ints("layers")]
                c = sum(channels[i] for i in sources)
            elif layer.type == "yolo":
                mask = layer.ints("mask")
                flat = [float(v) for v in layer.options["anchors"].split(",") if v.strip()]
                anchors = [(flat[2 * m], flat[2 * m + 1]) for m in mask]
                self.classes = layer.int("classes")
                if c != len(mask) * (5 + self.classes):
                    raise ColmaskError(f"darknet cfg: the layer before yolo layer {index} has "
                                       f"{c} filters, not {len(mask)} x (5 + {self.classes})")
                module = YoloHead(anchors, self.classes, layer.float("scale_x_y", 1.0))
            channels.append(c)
            self.modules_.append(module)
        if not any(layer.type == "yolo" for layer in layers):
            raise ColmaskError("darknet cfg has no [yolo] layer: not a YOLO detector")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        input_hw = (x.shape[-2], x.shape[-1])
        outputs: list[torch.Tensor] = []
        detections = []
        for index, (layer, module) in enumerate(zip(self.layers, self.modules_, strict=True)):
            if layer.type == "convolutional":
                x = module(x)
            elif layer.type == "maxpool":
                size, stride = layer.int("size"), layer.int("stride", 1)
                padding = layer.int("padding", size - 1)  # Darknet pads size - 1 in all
                x = F.pad(x, (padding // 2, padding - padding // 2) * 2, value=float("-inf"))
                x = F.max_pool2d(x, size, stride)
            elif layer.type == "route":
                sources = [i if i >= 0 else index + i for i in layer.ints("layers")]
                x = torch.cat([outputs[i] for i in sources], dim=1)
            elif layer.type == "shortcut":
                source = layer.int("from")
                x = x + outputs[source if source >= 0 else index + source]
            elif layer.type == "upsample":
                x = F.interpolate(x, scale_factor=layer.int("stride", 2), mode="nearest")
            elif layer.type == "yolo":
                detections.append(module(x, input_hw))
            outputs.append(x)
        return torch.cat(detections, dim=1)

    def load_weights(self, path: Path) -> None:
        """Darknet's weight order into the convolutions; refuses a size mismatch."""
        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            raise ColmaskError(f"cannot read darknet weights {path}: {exc.strerror}") from exc
        if len(data) < 20:
            raise ColmaskError(f"{path} is not a darknet weights file ({len(data)} bytes)")
        major, minor, _ = np.frombuffer(data[:12], np.int32)
        offset = 20 if major * 10 + minor >= 2 and major < 1000 and minor < 1000 else 16
        values = np.frombuffer(data[offset: offset + (len(data) - offset) // 4 * 4], np.float32)
        position = 0

        def take(tensor: torch.Tensor) -> None:
            nonlocal position
            n = tensor.numel()
            if position + n > len(values):
                raise ColmaskError(f"darknet weights {path} are too short for this cfg "
                                   f"({len(values)} values; a truncated file or another model)")
            tensor.data.copy_(torch.from_numpy(values[position: position + n].copy())
                              .view_as(tensor))
            position += n

        for layer, module in zip(self.layers, self.modules_, strict=True):
            if layer.type != "convolutional":
                continue
            conv = module.conv
            if "bn" in module._modules:
                bn = module.bn
                for tensor in (bn.bias, bn.weight, bn.running_mean, bn.running_var):
                    take(tensor)
            else:
                take(conv.bias)
            take(conv.weight)
        if position != len(values):
            raise ColmaskError(f"darknet weights {path} hold {len(values) - position} values "
                               "more than this cfg needs (weights of another model?)")
