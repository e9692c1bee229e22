"""Figures for reports, drawn with OpenCV and numpy only (no plotting library, no display).

- :func:`mask_overlay`: an image with its invalid pixels tinted and outlined;
- :func:`draw_points`: prompt points / outliers on an image (like the paper's Figure 3);
- :func:`overview_view`, :func:`render_cloud`: a cloud splatted with a z-buffer from one viewpoint,
  so several methods' clouds can be shown from the same view and crop (Figures 5, 7);
- :func:`bar_chart`: horizontal bars with labels and values (runtime charts).

Images are [H x W x 3] uint8 **RGB** in and out; :func:`save_png` writes them.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colmask.files import write_image

OCCLUDER_RGB = (255, 40, 40)


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    return write_image(Path(path).with_suffix(".png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def mask_overlay(
    image: np.ndarray, valid: np.ndarray, color=OCCLUDER_RGB, alpha: float = 0.45
) -> np.ndarray:
    """Tint the invalid pixels (``valid`` [H x W] bool, False = masked) and draw their outline."""
    if image.shape[:2] != valid.shape:
        raise ValueError(f"image {image.shape[:2]} and mask {valid.shape} differ in size")
    out = image.astype(np.float32).copy()
    invalid = ~valid
    out[invalid] = (1 - alpha) * out[invalid] + alpha * np.asarray(color, np.float32)
    out = out.astype(np.uint8)
    contours, _ = cv2.findContours(invalid.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, color, 1, cv2.LINE_AA)
    return out


def draw_points(
    image: np.ndarray, points: np.ndarray, color=(255, 220, 0), radius: int = 3
) -> np.ndarray:
    """Draw [N x 2] (x, y) px points as filled circles with a dark rim."""
    out = image.copy()
    for x, y in np.asarray(points, np.float32).reshape(-1, 2):
        centre = (round(float(x)), round(float(y)))
        cv2.circle(out, centre, radius + 1, (0, 0, 0), -1, cv2.LINE_AA)
        cv2.circle(out, centre, radius, color, -1, cv2.LINE_AA)
    return out


def overview_view(
    points: np.ndarray, size: tuple[int, int] = (640, 480), viewer: np.ndarray | None = None
):
    """A viewpoint that frames the central 98% of ``points`` [N x 3] along its thinnest axis.

    A site seen from above is a thin slab, so its smallest principal axis is the
    up direction whatever frame SfM chose. ``viewer`` (e.g. the mean camera centre)
    picks the side to look from. Returns ``(K [3 x 3], cam_from_world [3 x 4])``;
    compute it once and pass it to :func:`render_cloud` for every method's cloud.
    """
    lo, hi = np.percentile(points, [1, 99], axis=0)
    core = points[np.all((points >= lo) & (points <= hi), axis=1)]
    centre = core.mean(axis=0)
    _, _, axes = np.linalg.svd(core - centre, full_matrices=False)
    right, down, forward = axes[0], axes[1], axes[2]
    if viewer is not None and np.dot(np.asarray(viewer) - centre, forward) > 0:
        forward = -forward  # look from the viewer's side towards the cloud
    down = np.cross(forward, right)  # keep the frame right-handed
    R = np.stack([right, down, forward])
    local = (core - centre) @ R.T
    width, height = size
    span = max(np.ptp(local[:, 0]) / width, np.ptp(local[:, 1]) / height) * 1.05
    distance = max(float(np.ptp(local[:, 2])) * 4, float(np.ptp(local[:, 0])), 1e-6)
    focal = distance / max(span, 1e-12)
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    eye = centre - forward * distance
    return K, np.hstack([R, (-R @ eye)[:, None]])


def render_cloud(
    points: np.ndarray,
    colors: np.ndarray | None,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    size: tuple[int, int] = (640, 480),
    point_px: int = 2,
    background=(255, 255, 255),
) -> np.ndarray:
    """Splat [N x 3] points (``colors`` [N x 3] uint8 RGB, or depth-shaded) with a z-buffer."""
    width, height = size
    image = np.empty((height, width, 3), np.uint8)
    image[:] = background
    if len(points) == 0:
        return image
    in_cam = points @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    front = in_cam[:, 2] > 1e-6
    in_cam = in_cam[front]
    if colors is None:
        z = in_cam[:, 2]
        shade = 1 - (z - z.min()) / max(float(np.ptp(z)), 1e-9)
        colors = np.stack([60 + 150 * shade, 90 + 120 * shade, 200 - 60 * shade], 1)
    colors = np.asarray(colors)[front].astype(np.uint8)
    uv = in_cam[:, :2] / in_cam[:, 2:3] @ K[:2, :2].T + K[:2, 2]
    order = np.argsort(-in_cam[:, 2])  # far first, near points overwrite them
    uv, colors = uv[order], colors[order]
    for dy in range(point_px):
        for dx in range(point_px):
            u = np.floor(uv[:, 0]).astype(int) + dx
            v = np.floor(uv[:, 1]).astype(int) + dy
            inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
            image[v[inside], u[inside]] = colors[inside]
    return image


def bar_chart(
    labels: list[str], values: list[float], unit: str = "s", width: int = 640
) -> np.ndarray:
    """Horizontal bars, one per label, with the value printed at the end of each bar."""
    row, pad, label_w = 28, 10, 170
    height = pad * 2 + row * max(len(labels), 1)
    image = np.full((height, width, 3), 255, np.uint8)
    top = max(values, default=0) or 1.0
    span = width - label_w - 90
    for i, (label, value) in enumerate(zip(labels, values, strict=True)):
        y = pad + i * row
        cv2.putText(image, label[:22], (pad, y + 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (20, 20, 20), 1, cv2.LINE_AA)
        length = int(span * value / top)
        cv2.rectangle(image, (label_w, y + 5), (label_w + length, y + row - 5), (70, 110, 200), -1)
        cv2.putText(image, f"{value:.1f} {unit}", (label_w + length + 6, y + 19),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    return image


def tile(images: list[np.ndarray], columns: int, captions: list[str] | None = None) -> np.ndarray:
    """Grid of equally sized RGB images with optional captions above each."""
    if not images:
        raise ValueError("tile needs at least one image")
    h, w = images[0].shape[:2]
    cap = 22 if captions else 0
    rows = -(-len(images) // columns)
    sheet = np.full((rows * (h + cap), columns * w, 3), 255, np.uint8)
    for i, img in enumerate(images):
        r, c = divmod(i, columns)
        y, x = r * (h + cap), c * w
        sheet[y + cap:y + cap + h, x:x + w] = cv2.resize(img, (w, h))
        if captions:
            cv2.putText(sheet, captions[i][:40], (x + 4, y + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (20, 20, 20), 1, cv2.LINE_AA)
    return sheet
