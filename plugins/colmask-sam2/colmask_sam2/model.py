"""Building SAM2.1 from a Hydra config and a local checkpoint, with errors that say what to fix.

Checkpoints are Meta's format, ``{"model": state_dict}``, loaded strictly
(``sam2.build_sam._load_checkpoint`` does the same, but fails with a bare
RuntimeError). Nothing is ever downloaded.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from colmask.errors import ColmaskError

#: short names -> the Hydra config inside the sam2 package, and Meta's checkpoint file name
CONFIGS = {
    "t": ("configs/sam2.1/sam2.1_hiera_t.yaml", "sam2.1_hiera_tiny.pt"),
    "s": ("configs/sam2.1/sam2.1_hiera_s.yaml", "sam2.1_hiera_small.pt"),
    "b+": ("configs/sam2.1/sam2.1_hiera_b+.yaml", "sam2.1_hiera_base_plus.pt"),
    "l": ("configs/sam2.1/sam2.1_hiera_l.yaml", "sam2.1_hiera_large.pt"),
}
#: Hiera trunk (embed_dim, number of blocks) of each config, to name a mismatched checkpoint
TRUNKS = {(96, 12): "t", (96, 16): "s", (112, 24): "b+", (144, 48): "l"}
#: the paper's predictor (section 4.2, Table A1)
DEFAULT_CONFIG = "l"


def resolve_config(config: str) -> str:
    """``t``/``s``/``b+``/``l`` (or ``hiera_l``, ``sam2.1_hiera_l``, full name) -> Hydra name."""
    key = re.sub(r"^(configs/sam2\.1/)?(sam2\.1_)?(hiera_)?", "", str(config))
    key = key.removesuffix(".yaml").lower()
    key = {"tiny": "t", "small": "s", "base_plus": "b+", "base+": "b+", "large": "l"}.get(key, key)
    if key not in CONFIGS:
        raise ColmaskError(
            f"unknown SAM2.1 config {config!r}; valid: {', '.join(CONFIGS)} "
            f"({', '.join(c for c, _ in CONFIGS.values())})"
        )
    return CONFIGS[key][0]


def _short(config_name: str) -> str:
    return next(k for k, (c, _) in CONFIGS.items() if c == config_name)


def resolve_device(device: str | None) -> str:
    """None -> cuda when present, else cpu; an explicit cuda without a GPU is an error."""
    import torch

    if device is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ColmaskError(f"device {device!r} requested but torch sees no CUDA device")
    return str(device)


def _guess_config(state_dict: dict[str, Any]) -> str | None:
    weight = state_dict.get("image_encoder.trunk.patch_embed.proj.weight")
    if weight is None:
        return None
    blocks = {
        int(m.group(1))
        for k in state_dict
        if (m := re.match(r"image_encoder\.trunk\.blocks\.(\d+)\.", k))
    }
    return TRUNKS.get((int(weight.shape[0]), len(blocks)))


def checkpoint_path(checkpoint: str | Path | None, config_name: str) -> Path:
    """The checkpoint file, checked to exist; the error names it and the expected file."""
    expected = CONFIGS[_short(config_name)][1]
    if checkpoint is None:
        raise ColmaskError(
            f"SAM2 needs a local checkpoint: pass --checkpoint PATH (for {config_name}: "
            f"{expected}; colmask never downloads weights)"
        )
    path = Path(checkpoint).expanduser()
    if not path.is_file():
        raise ColmaskError(
            f"SAM2 checkpoint not found: {path} (expected e.g. {expected} for {config_name})"
        )
    return path


def read_checkpoint(checkpoint: str | Path | None, config_name: str) -> dict[str, Any]:
    """The state dict of a local SAM2.1 checkpoint; a missing or odd file is named."""
    import torch

    path = checkpoint_path(checkpoint, config_name)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ColmaskError(f"cannot read SAM2 checkpoint {path}: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("model"), dict):
        raise ColmaskError(
            f"{path} is not a SAM2 checkpoint (expected a dict with a 'model' state dict)"
        )
    return data["model"]


def load_state(model, state_dict: dict[str, Any], path: str | Path, config_name: str) -> None:
    """Strict load; a mismatch names the file, the config and, if it can, the right config."""
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        guess = _guess_config(state_dict)
        hint = (
            f"; it looks like a hiera {guess} checkpoint: pass config={guess}"
            if guess is not None and CONFIGS[guess][0] != config_name
            else ""
        )
        first = str(exc).splitlines()[1].strip() if "\n" in str(exc) else str(exc)
        raise ColmaskError(
            f"SAM2 checkpoint {path} does not match config {config_name}{hint} ({first[:160]})"
        ) from exc


def build(
    config: str = DEFAULT_CONFIG,
    checkpoint: str | Path | None = None,
    device: str | None = None,
    *,
    video: bool = False,
):
    """A SAM2.1 model (``SAM2Base``, or ``SAM2VideoPredictor`` if ``video``) in eval mode."""
    config_name = resolve_config(config)
    state_dict = read_checkpoint(checkpoint, config_name)
    device = resolve_device(device)
    try:
        from sam2.build_sam import build_sam2, build_sam2_video_predictor
    except ImportError as exc:
        raise ImportError(
            f"SAM2 is not installed ({exc}); install it with: "
            "SAM2_BUILD_CUDA=0 pip install --no-build-isolation sam2==1.1.0 "
            "and pip install ./plugins/colmask-sam2"
        ) from exc
    builder = build_sam2_video_predictor if video else build_sam2
    # build on the CPU without weights, then load strictly for a readable mismatch error
    model = builder(config_name, ckpt_path=None, device="cpu", mode="eval")
    load_state(model, state_dict, checkpoint, config_name)
    return model.to(device).eval()
