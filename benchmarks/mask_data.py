"""Data for the wider occluder-mask evaluation: real footage with occluders of known shape.

    python benchmarks/mask_data.py composite SRC OUT --kind rig+overlay --seed 0 [--object-gt GT]
    python benchmarks/mask_data.py build OUT [--split tune|held-out] [--kinds rig,rig+overlay]

- :func:`composite` draws an occluder that rides with the camera onto every frame of a
  real video (a crane hook block on cables, a burnt-in date/time plate, or both) and
  writes it in the synthetic-sequence layout (CONTRACTS.md), so ``colmask eval masks
  OUT/masks OUT/gt/masks [--ignore OUT/gt/camera_mask.png]`` scores it as it is;
- :data:`DAVIS_TUNE` / :data:`DAVIS_HELD_OUT` split the DAVIS sequences of the shared
  data folder, :func:`data_root` finds that folder, :func:`photo_sets` lists the real
  photo sets without any occluder (false-positive checks).

The data folder (``COLMASK_DATA``) holds ``davis/<seq>/images``
and ``gt/`` (DAVIS polarity: 255 = object), ``sceaux/images`` and
``extra/<name>/images`` with a ``SOURCE.txt`` each (repository, path, licence).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from colmask import __version__
from colmask.errors import ColmaskError
from colmask.files import finish_output, prepare_output, write_bytes, write_json
from colmask.images import list_images
from colmask.io.mask_files import CAMERA_MASK, colmap_mask_name, write_mask
from colmask.synth import imaging

DAVIS_TUNE = ("soapbox", "scooter-black", "cows", "goat")
DAVIS_HELD_OUT = ("breakdance", "drift-chicane", "horsejump-high", "kite-surf", "libby",
                  "parkour")
KINDS = ("rig", "overlay", "rig+overlay")
JPEG_QUALITY = 92
#: DAVIS masks are 0/255 but a resampled copy may not be: above this = object
OBJECT_THRESHOLD = 127
#: a pixel at least this much covered by the anti-aliased rig is occluder: the rule of a
#: renderer that samples pixel centres, as colmask.synth does, so both GTs agree
COVERAGE = 0.5
#: std of the per-pixel colour noise on the rig, in 8-bit levels
COLOR_NOISE = 4.0


# -- where the data lives ---------------------------------------------------------------------

def data_root() -> Path | None:
    """The data folder, ``$COLMASK_DATA``; None when it is not set.

    A ``COLMASK_DATA`` that is not a folder is an error, not a silent fallback.
    """
    env = os.environ.get("COLMASK_DATA")
    if env:
        root = Path(env).expanduser()
        if not root.is_dir():
            raise ColmaskError(f"COLMASK_DATA={env} is not a folder")
        return root
    return None


def photo_sets(root: str | os.PathLike) -> dict[str, Path]:
    """Image folders of real photo sets with no occluder, by name: ``sceaux`` and every
    ``extra/<name>/images`` under ``root``; the ones not there are left out."""
    root = Path(root)
    found = {}
    if (root / "sceaux" / "images").is_dir():
        found["sceaux"] = root / "sceaux" / "images"
    extra = root / "extra"
    if extra.is_dir():
        for folder in sorted(extra.iterdir()):
            if (folder / "images").is_dir():
                found[folder.name] = folder / "images"
    return found


def davis_sets(root: str | os.PathLike, names=DAVIS_TUNE) -> dict[str, Path]:
    """``davis/<name>`` folders (``images/``, ``gt/``) under ``root``; a missing one is an error."""
    found = {name: Path(root) / "davis" / name for name in names}
    missing = [name for name, path in found.items() if not (path / "images").is_dir()]
    if missing:
        raise ColmaskError(f"DAVIS sequence(s) not in {Path(root) / 'davis'}: {', '.join(missing)}")
    return found


# -- the hook rig -----------------------------------------------------------------------------

class _Rig:
    """A hook block (a textured quadrilateral) on 2-4 cables from the top edge, plus a hook.

    Everything is drawn in image coordinates: the rig hangs from the camera's trolley, so
    it stays near one place in the image and only sways. Fixed by ``rng`` at construction;
    :meth:`draw` then uses ``noise_rng`` for the per-frame jitter and colour noise.
    """

    def __init__(self, width: int, height: int, rng: np.random.Generator):
        self.width, self.height = width, height
        scale = min(width, height)
        block_w = rng.uniform(0.10, 0.16) * scale
        block_h = block_w * rng.uniform(0.8, 1.3)
        cx, cy = rng.uniform(0.35, 0.65) * width, rng.uniform(0.40, 0.60) * height
        # a slightly skewed rectangle: the block is seen a little obliquely
        skew = rng.uniform(-0.12, 0.12, size=(4, 2)) * block_w
        corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
        self.block = corners * [block_w, block_h] + skew + [cx, cy]  # [4 x 2] px, clockwise
        top_l, top_r = self.block[0], self.block[1]
        n = int(rng.integers(2, 5))
        along = np.linspace(0.15, 0.85, n)
        self.cable_bottom = top_l + along[:, None] * (top_r - top_l)  # [n x 2] on the block top
        # the cables converge toward the block: their tops (above the frame) spread wider
        spread = rng.uniform(1.5, 3.0)
        self.cable_top = np.stack([cx + (self.cable_bottom[:, 0] - cx) * spread,
                                   np.full(n, -0.05 * height)], axis=1)
        self.cable_px = rng.integers(2, 7, size=n)  # line widths, 2-6 px
        self.hook_radius = block_w * rng.uniform(0.22, 0.32)
        # sway: a few px, slow, with a phase; the cable tops move a fifth as much
        self.amplitude = rng.uniform(2.0, 6.0, size=2) * [1.0, 0.4]
        self.period = rng.uniform(25.0, 70.0, size=2)  # frames
        self.phase = rng.uniform(0, 2 * np.pi, size=2)
        self.jitter_px = 0.4
        hazard = np.array([[235, 185, 20], [240, 120, 20], [210, 40, 30]], np.float32)
        self.block_rgb = hazard[rng.integers(0, len(hazard))] * rng.uniform(0.85, 1.05)
        self.cable_rgb = np.float32(rng.uniform(35, 75))
        self.texture = self._texture(rng, int(np.ceil(block_w)) + 2, int(np.ceil(block_h)) + 2)

    def _texture(self, rng, w: int, h: int) -> np.ndarray:
        """[h x w x 4] float32 RGBA: the block's paint with black hazard stripes, side
        shading and grime, alpha 1 inside and a 1 px transparent rim for anti-aliasing."""
        rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
        stripes = ((cols + rows) / max(w, h) * rng.uniform(3, 6)) % 1.0 < 0.5
        band = rows < rng.uniform(0.25, 0.45) * h  # striped upper band, plain lower part
        rgb = np.broadcast_to(self.block_rgb, (h, w, 3)).copy()
        rgb[band & stripes] = 25
        shade = 1.0 - 0.35 * (cols / max(w - 1, 1)) ** 1.5  # lit from the left
        grime = 1.0 + rng.normal(0, 0.08, (h, w)).astype(np.float32)
        rgb *= (shade * grime)[..., None]
        alpha = np.zeros((h, w), np.float32)
        alpha[1:-1, 1:-1] = 1.0
        return np.dstack([np.clip(rgb, 0, 255), alpha]).astype(np.float32)

    def offset(self, frame: int, noise_rng: np.random.Generator) -> np.ndarray:
        """(dx, dy) px of the block at ``frame``: a sinusoidal sway plus a little jitter."""
        sway = self.amplitude * np.sin(2 * np.pi * frame / self.period + self.phase)
        return sway + noise_rng.normal(0, self.jitter_px, 2)

    def draw(self, frame: int, noise_rng: np.random.Generator) -> list[tuple[np.ndarray, ...]]:
        """The layers of ``frame``, back to front: (rgb [H x W x 3], alpha [H x W]) float32."""
        shape = (self.height, self.width)
        d = self.offset(frame, noise_rng)
        layers = []
        cables = np.zeros(shape, np.uint8)
        for top, bottom, px in zip(self.cable_top + 0.2 * d, self.cable_bottom + d,
                                   self.cable_px, strict=True):
            cv2.line(cables, _fixed(top), _fixed(bottom), 255, int(px), cv2.LINE_AA, _SHIFT)
        rgb = np.full((*shape, 3), self.cable_rgb, np.float32)
        layers.append((rgb, cables.astype(np.float32) / 255))
        h, w = self.texture.shape[:2]
        # the alpha edges lie half-way between the rim and the first inner texel
        src = np.float32([[0.5, 0.5], [w - 1.5, 0.5], [w - 1.5, h - 1.5], [0.5, h - 1.5]])
        warp = cv2.getPerspectiveTransform(src, np.float32(self.block + d))
        block = cv2.warpPerspective(self.texture, warp, (self.width, self.height),
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        layers.append((block[..., :3], block[..., 3]))
        hook = np.zeros(shape, np.uint8)
        bottom_mid = (self.block[2] + self.block[3]) / 2 + d
        r = self.hook_radius
        shank_end = bottom_mid + [0, r]
        cv2.line(hook, _fixed(bottom_mid), _fixed(shank_end), 255, max(2, round(r / 3)),
                 cv2.LINE_AA, _SHIFT)
        cv2.ellipse(hook, _fixed(shank_end + [0, r]), _fixed((r, r)), 0, -90, 200, 255,
                    max(2, round(r / 3)), cv2.LINE_AA, _SHIFT)
        layers.append((np.full((*shape, 3), 0.5 * self.block_rgb, np.float32),
                       hook.astype(np.float32) / 255))
        return layers


_SHIFT = 4  # OpenCV drawing at 1/16 px, so the sway moves the rig smoothly


def _fixed(xy) -> tuple[int, int]:
    return tuple(int(round(float(v) * (1 << _SHIFT))) for v in xy)


# -- the date/time plate ----------------------------------------------------------------------

class _Overlay:
    """A burnt-in date/time plate in one corner; a timelapse clock, so digits change
    every frame (``step_s`` >= 1 s per frame)."""

    CORNERS = ("bottom-left", "bottom-right", "top-left", "top-right")

    def __init__(self, width: int, height: int, rng: np.random.Generator):
        self.width, self.height = width, height
        self.corner = self.CORNERS[int(rng.integers(0, 4))]
        self.margin = int(rng.integers(4, 16))
        self.start_s = float(rng.integers(0, 400 * 86400))  # days after imaging.START
        self.step_s = int(rng.integers(1, 11))

    def time_s(self, frame: int) -> float:
        return self.start_s + frame * self.step_s

    def draw(self, rgb: np.ndarray, frame: int) -> tuple[int, int, int, int]:
        """Burn the plate into ``rgb`` (in place); return its box (x0, y0, x1, y1) px,
        end-exclusive."""
        # imaging.timestamp anchors the plate at its bottom-left: measure it on a scratch frame
        scratch = np.zeros((self.height, self.width, 3), np.uint8)
        x0, y0, x1, y1 = imaging.timestamp(scratch, self.time_s(frame), (0, self.height))
        plate_w, plate_h = x1 - x0, y1 - y0
        left = self.corner.endswith("left")
        x = self.margin if left else self.width - self.margin - plate_w
        y = self.height - self.margin if self.corner.startswith("bottom") else self.margin + plate_h
        # a frame narrower than the plate clips it at the right, never wraps it round
        x, y = max(0, x), min(self.height, y)
        return imaging.timestamp(rgb, self.time_s(frame), (x, y))


# -- compositing ------------------------------------------------------------------------------

def composite(source_images_dir: str | os.PathLike, out_dir: str | os.PathLike, *, seed: int,
              kind: str, object_gt_dir: str | os.PathLike | None = None,
              overwrite: bool = False) -> Path:
    """Draw a camera-fixed occluder of ``kind`` onto every image of ``source_images_dir``.

    Writes ``out/images/<stem>.jpg`` (JPEG q 92), ``out/gt/masks/<stem>.jpg.png`` (COLMAP
    polarity: 255 = valid, 0 = occluder), ``out/gt/camera_mask.png`` (all 255: real frames
    have no border) and ``out/manifest.json``; returns ``out``. A pixel is occluder when the
    rig covers at least half of it (:data:`COVERAGE`), the plate holds it or, with ``object_gt_dir``
    (DAVIS ``gt/<stem>.png``, 255 = object), when it shows the object, which moves on its
    own. The same arguments give byte-identical files; a finished ``out`` is refused
    unless ``overwrite``.
    """
    if kind not in KINDS:
        raise ColmaskError(f"unknown composite kind {kind!r}; valid: {', '.join(KINDS)}")
    sequence = list_images(source_images_dir)
    width, height = sequence.size
    inputs = [source_images_dir] + ([object_gt_dir] if object_gt_dir is not None else [])
    out = prepare_output(out_dir, overwrite=overwrite, inputs=inputs)
    for stale in (out / "images", out / "gt"):
        # an interrupted run is composited again from scratch, as colmask.synth does: frames
        # are cheap, and no frame of an earlier attempt on other footage may linger
        shutil.rmtree(stale, ignore_errors=True)
    rig_rng, noise_rng, overlay_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    rig = _Rig(width, height, rig_rng) if "rig" in kind else None
    overlay = _Overlay(width, height, overlay_rng) if "overlay" in kind else None
    shares = {"drawn": [], "object": [], "occluder": []}
    names = []
    for i in range(len(sequence)):
        rgb = sequence.read(i).astype(np.float32)
        drawn = np.zeros((height, width), bool)
        if rig is not None:
            for color, alpha in rig.draw(i, noise_rng):
                touched = alpha > 0
                # colour noise, so the rig is not flat paint (the footage has sensor noise)
                noise = noise_rng.normal(0, COLOR_NOISE, (int(touched.sum()), 3))
                a = alpha[touched][:, None]
                rgb[touched] += a * (color[touched] + noise.astype(np.float32) - rgb[touched])
                drawn |= alpha >= COVERAGE
        rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        if overlay is not None:
            x0, y0, x1, y1 = overlay.draw(rgb, i)
            drawn[y0:y1, x0:x1] = True
        stem = Path(sequence.names[i]).with_suffix("").as_posix()
        name = f"{stem}.jpg"
        obj = (_object_mask(Path(object_gt_dir), stem, (width, height))
               if object_gt_dir is not None else np.zeros_like(drawn))
        invalid = drawn | obj
        write_bytes(out / "images" / name, imaging.encode_jpeg(rgb, JPEG_QUALITY))
        write_mask(out / "gt" / "masks" / colmap_mask_name(name), ~invalid)
        names.append(name)
        shares["drawn"].append(drawn.mean())
        shares["object"].append(obj.mean())
        shares["occluder"].append(invalid.mean())
    write_mask(out / "gt" / CAMERA_MASK, np.ones((height, width), bool))
    write_json(out / "manifest.json", {
        "kind": kind, "seed": seed, "source": str(Path(source_images_dir).resolve()),
        "object_gt": str(Path(object_gt_dir).resolve()) if object_gt_dir is not None else None,
        "colmask_version": __version__, "frames": len(names), "width": width, "height": height,
        # mean over frames of the share of pixels that are 0 in gt/masks
        "occluder_share": float(np.mean(shares["occluder"])),
        "drawn_share": float(np.mean(shares["drawn"])),
        "object_share": float(np.mean(shares["object"])),
        "rig": _rig_record(rig), "overlay": _overlay_record(overlay),
        "masks": "gt/masks/<name>.png: 0 = drawn occluder (rig, plate) or the moving object, "
                 "255 = valid; gt/camera_mask.png: all 255 (no frame border)",
        "images": names,
    })
    finish_output(out)
    return out


def _object_mask(gt_dir: Path, stem: str, size: tuple[int, int]) -> np.ndarray:
    """[H x W] bool, True = object, from DAVIS ``gt_dir/<stem>.png`` (255 = object)."""
    path = gt_dir / f"{stem}.png"
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
    if mask is None:
        raise ColmaskError(f"object mask not found or unreadable: {path}")
    if (mask.shape[1], mask.shape[0]) != size:
        raise ColmaskError(f"object mask {path} is {mask.shape[1]}x{mask.shape[0]}, its image "
                           f"{size[0]}x{size[1]}")
    return mask > OBJECT_THRESHOLD


def _rig_record(rig: _Rig | None) -> dict | None:
    if rig is None:
        return None
    return {"block_px": rig.block.round(2), "cables": len(rig.cable_px),
            "cable_width_px": rig.cable_px, "sway_amplitude_px": rig.amplitude.round(2),
            "sway_period_frames": rig.period.round(1), "jitter_px": rig.jitter_px}


def _overlay_record(overlay: _Overlay | None) -> dict | None:
    if overlay is None:
        return None
    start = imaging.START + dt.timedelta(seconds=overlay.start_s)
    return {"corner": overlay.corner, "margin_px": overlay.margin,
            "start": start.isoformat(sep=" "), "step_s": overlay.step_s}


# -- command line -----------------------------------------------------------------------------

def build(out: Path, root: Path, split: str, kinds: list[str], seeds: list[int],
          overwrite: bool = False) -> list[Path]:
    """Composite every DAVIS sequence of ``split`` once per kind and seed into
    ``out/<seq>-<kind>-s<seed>``, the DAVIS object counted as occluder."""
    names = DAVIS_TUNE if split == "tune" else DAVIS_HELD_OUT
    done = []
    for seq, folder in davis_sets(root, names).items():
        for kind in kinds:
            for seed in seeds:
                target = out / f"{seq}-{kind.replace('+', '-')}-s{seed}"
                if target.is_dir() and (target / "manifest.json").is_file() and not overwrite:
                    done.append(target)  # finished earlier: stages chain, work is not redone
                    continue
                done.append(composite(folder / "images", target, seed=seed, kind=kind,
                                      object_gt_dir=folder / "gt", overwrite=overwrite))
                print(target)
    return done


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    one = sub.add_parser("composite", help="one composite sequence")
    one.add_argument("source", type=Path, help="folder of the real frames")
    one.add_argument("out", type=Path)
    one.add_argument("--object-gt", type=Path, help="DAVIS gt/ folder (255 = object)")
    many = sub.add_parser("build", help="every DAVIS sequence of a split")
    many.add_argument("out", type=Path)
    many.add_argument("--split", choices=("tune", "held-out"), default="tune")
    many.add_argument("--kinds", default="rig,rig+overlay",
                      help="comma-separated: " + ", ".join(KINDS))
    many.add_argument("--seeds", default="0", help="comma-separated")
    for p in (one, many):
        p.add_argument("--overwrite", action="store_true")
    one.add_argument("--kind", choices=KINDS, default="rig+overlay")
    one.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.command == "composite":
        print(composite(args.source, args.out, seed=args.seed, kind=args.kind,
                        object_gt_dir=args.object_gt, overwrite=args.overwrite))
        return
    root = data_root()
    if root is None:
        raise SystemExit("no data folder: set COLMASK_DATA (docs/masks.md, \"The evaluation set\")")
    kinds = [k for k in args.kinds.split(",") if k]
    for kind in kinds:
        if kind not in KINDS:
            raise SystemExit(f"unknown kind {kind!r}; valid: {', '.join(KINDS)}")
    build(args.out, root, args.split, kinds, [int(s) for s in args.seeds.split(",")],
          args.overwrite)


if __name__ == "__main__":
    main()
