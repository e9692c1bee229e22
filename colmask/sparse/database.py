"""Masks applied inside a COLMAP database: keypoints, descriptors and matches.

The paper's correspondence filter (section 3.3.1) keeps a match between
keypoint x of image i and x' of image j only if v_ij = M_i(x) * M_j(x') = 1.
For a database colmask extracted with ``ImageReaderOptions.mask_path`` it is a
no-op; for a database made elsewhere (features extracted before anyone had
masks, COLMAP's trap in colmap#1650) it is what makes the masks count.

Tables are edited with plain ``sqlite3`` rather than pycolmap's Database so
the same code reads databases written by COLMAP 3.8 (no ``type`` column in
``descriptors``, no rigs/frames) and by 4.x: only the columns both share are
touched. Blobs: keypoints float32 [N x 2|4|6], descriptors [N x D] of any
element type (rows are sliced as bytes), matches uint32 [M x 2].
"""

from __future__ import annotations

import shutil
import sqlite3
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pycolmap

from colmask.errors import ColmaskError
from colmask.files import atomic_path, refuse_existing_file, write_json
from colmask.io.mask_files import find_masks, read_mask
from colmask.progress import progress

#: COLMAP's kMaxNumImages: pair_id = id1 * MAX_IMAGE_ID + id2 with id1 < id2 (3.x and 4.x)
MAX_IMAGE_ID = 2147483647


def pair_id_to_images(pair_id: int) -> tuple[int, int]:
    return int(pair_id // MAX_IMAGE_ID), int(pair_id % MAX_IMAGE_ID)


@dataclass
class MaskFilterStats:
    """What a mask filter removed; counts over the whole database."""

    images: int = 0
    keypoints_before: int = 0
    keypoints_after: int = 0
    matches_before: int = 0  # raw (unverified) correspondences
    matches_after: int = 0
    pairs_changed: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


def keypoint_validity(xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Which keypoints lie on valid pixels: [N] bool for xy [N x 2] px and valid [H x W] bool.

    COLMAP puts the centre of the top-left pixel at (0.5, 0.5) and looks the mask
    up at (int(x), int(y)), dropping keypoints outside it; this does the same, so
    filtering here and filtering at extraction keep the same keypoints.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    # a non-finite or absurd coordinate lies on no pixel (and must not overflow the cast)
    xy = np.nan_to_num(xy, nan=-1.0, posinf=-1.0, neginf=-1.0).clip(-1.0, 2.0**31)
    if valid.ndim != 2:
        raise ValueError(f"a validity map is [H x W], got shape {valid.shape}")
    cols = np.floor(xy[:, 0]).astype(np.int64)
    rows = np.floor(xy[:, 1]).astype(np.int64)
    inside = (cols >= 0) & (rows >= 0) & (cols < valid.shape[1]) & (rows < valid.shape[0])
    keep = np.zeros(len(xy), dtype=bool)
    keep[inside] = valid[rows[inside], cols[inside]]
    return keep


def _connect(database: Path) -> sqlite3.Connection:
    if not Path(database).is_file():
        raise ColmaskError(f"database not found: {database}")
    try:
        conn = sqlite3.connect(database)
        conn.execute("SELECT image_id, name, camera_id FROM images LIMIT 1")
    except sqlite3.DatabaseError as exc:
        raise ColmaskError(f"{database} is not a COLMAP database: {exc}") from exc
    return conn


@contextmanager
def _database_errors(database: Path) -> Iterator[None]:
    """sqlite's errors on a damaged file (any query may be the first to touch a bad page)."""
    try:
        yield
    except sqlite3.Error as exc:
        raise ColmaskError(f"corrupt COLMAP database {database}: {exc}") from exc


def _blob(data, rows, cols, dtype: str, what: str, database: Path) -> np.ndarray:
    """A [rows x cols] array from a blob, its size checked against ``rows`` and ``cols`` first.

    ``cols=None``: any width that divides the blob (descriptors are sliced as bytes).
    """
    itemsize = np.dtype(dtype).itemsize
    if not isinstance(rows, int) or rows < 0 or (cols is not None and (
            not isinstance(cols, int) or cols < 1)):
        raise ColmaskError(f"corrupt COLMAP database {database}: {what} is {rows} x {cols}")
    if not isinstance(data, bytes) and not (data is None and rows == 0):
        raise ColmaskError(f"corrupt COLMAP database {database}: {what} has no data blob")
    data = data or b""
    width = cols if cols is not None else (len(data) // itemsize // rows if rows else 0)
    if len(data) != rows * width * itemsize or (cols is None and rows and not width):
        raise ColmaskError(
            f"corrupt COLMAP database {database}: {what} is {rows} x {cols or width} "
            f"{np.dtype(dtype).name} but its blob has {len(data)} bytes"
        )
    return np.frombuffer(data, dtype).reshape(rows, width)


def _image_masks(conn: sqlite3.Connection, masks_dir: Path) -> dict[int, np.ndarray]:
    """Validity map of every image in the database, checked against its camera's size."""
    rows = conn.execute(
        "SELECT images.image_id, images.name, cameras.width, cameras.height "
        "FROM images JOIN cameras ON images.camera_id = cameras.camera_id ORDER BY image_id"
    ).fetchall()
    if not rows:
        raise ColmaskError("the database holds no images")
    paths = find_masks(masks_dir, [name for _, name, _, _ in rows])
    return {
        image_id: read_mask(path, (width, height))
        for (image_id, _, width, height), path in zip(rows, paths, strict=True)
    }


def _mask_of(masks: dict[int, np.ndarray], image_id, database: Path) -> np.ndarray:
    if image_id not in masks:
        raise ColmaskError(
            f"corrupt COLMAP database {database}: keypoints of image {image_id}, which the "
            "images table does not hold"
        )
    return masks[image_id]


def _keypoints(image_id, n, cols, data, database: Path) -> np.ndarray:
    """[N x 2|4|6] float32 keypoints of one ``keypoints`` row."""
    kp = _blob(data, n, cols, "<f4", f"keypoints of image {image_id}", database)
    if n and cols < 2:
        raise ColmaskError(
            f"corrupt COLMAP database {database}: keypoints of image {image_id} have {cols} "
            "columns, need x and y"
        )
    return kp


def _read_keypoints_xy(conn: sqlite3.Connection, database: Path) -> dict[int, np.ndarray]:
    out = {}
    for row in conn.execute("SELECT image_id, rows, cols, data FROM keypoints"):
        out[row[0]] = _keypoints(*row, database)[:, :2]
    return out


def _filter_match_rows(conn, database: Path, keep_of: dict[int, np.ndarray], remap_of=None,
                       stats=None) -> None:
    """Drop matches with an invalid end (v_ij = 0), optionally renumbering keypoint indices."""
    updates = []
    for pair_id, n, data in conn.execute("SELECT pair_id, rows, data FROM matches").fetchall():
        if not n:
            continue
        matches = _blob(data, n, 2, "<u4", f"matches of pair {pair_id}", database)
        id1, id2 = pair_id_to_images(pair_id)
        keep1, keep2 = keep_of.get(id1), keep_of.get(id2)
        if keep1 is None or keep2 is None:
            continue  # no keypoints for one image: nothing the mask can say
        # indices past the keypoint list would be a corrupt database; drop rather than crash
        ok = (matches[:, 0] < len(keep1)) & (matches[:, 1] < len(keep2))
        ok[ok] = keep1[matches[ok, 0]] & keep2[matches[ok, 1]]
        stats.matches_before += n
        stats.matches_after += int(ok.sum())
        if ok.all() and remap_of is None:
            continue
        kept = matches[ok]
        if remap_of is not None:
            kept = np.stack([remap_of[id1][kept[:, 0]], remap_of[id2][kept[:, 1]]], axis=1)
        kept = np.ascontiguousarray(kept, dtype=np.uint32)
        updates.append((len(kept), kept.tobytes(), pair_id))
        stats.pairs_changed += int(not ok.all())
    conn.executemany("UPDATE matches SET rows = ?, data = ? WHERE pair_id = ?", updates)


def filter_matches(database: str | Path, masks_dir: str | Path) -> MaskFilterStats:
    """Apply v_ij = M_i(x) * M_j(x') to the raw matches of ``database`` in place.

    Keypoints stay (their indices are what the matches refer to); verified
    geometries are left alone, so call this before geometric verification.
    """
    database = Path(database)
    stats = MaskFilterStats()
    with closing(_connect(database)) as conn, _database_errors(database):
        masks = _image_masks(conn, Path(masks_dir))
        keep_of = {}
        for image_id, xy in _read_keypoints_xy(conn, database).items():
            keep = keypoint_validity(xy, _mask_of(masks, image_id, database))
            keep_of[image_id] = keep
            stats.keypoints_before += len(keep)
            stats.keypoints_after += int(keep.sum())
        stats.images = len(masks)
        _filter_match_rows(conn, database, keep_of, stats=stats)
        conn.commit()
    return stats


def remove_masked_keypoints(database: str | Path, masks_dir: str | Path) -> MaskFilterStats:
    """Delete keypoints in masked pixels with their descriptors and matches, in place.

    Matches are renumbered to the surviving keypoints; two-view geometries are
    deleted, since their inlier indices no longer mean anything (re-verify).
    """
    database = Path(database)
    stats = MaskFilterStats()
    with closing(_connect(database)) as conn, _database_errors(database):
        masks = _image_masks(conn, Path(masks_dir))
        stats.images = len(masks)
        keep_of, remap_of = {}, {}
        kp_rows = conn.execute("SELECT image_id, rows, cols, data FROM keypoints").fetchall()
        for image_id, n, cols, data in progress(kp_rows, desc="masking keypoints"):
            kp = _keypoints(image_id, n, cols, data, database)
            keep = keypoint_validity(kp[:, :2], _mask_of(masks, image_id, database))
            keep_of[image_id] = keep
            # old index -> new index; masked ones are never looked up (their matches go)
            remap_of[image_id] = (np.cumsum(keep) - 1).astype(np.uint32)
            stats.keypoints_before += n
            stats.keypoints_after += int(keep.sum())
            conn.execute(
                "UPDATE keypoints SET rows = ?, data = ? WHERE image_id = ?",
                (int(keep.sum()), np.ascontiguousarray(kp[keep]).tobytes(), image_id),
            )
            desc = conn.execute(
                "SELECT rows, data FROM descriptors WHERE image_id = ?", (image_id,)
            ).fetchone()
            if desc is not None and desc[0]:
                if desc[0] != n:
                    raise ColmaskError(
                        f"corrupt COLMAP database {database}: image {image_id} has {n} "
                        f"keypoints but {desc[0]} descriptors"
                    )
                raw = _blob(desc[1], n, None, "u1", f"descriptors of image {image_id}", database)
                conn.execute(
                    "UPDATE descriptors SET rows = ?, data = ? WHERE image_id = ?",
                    (int(keep.sum()), np.ascontiguousarray(raw[keep]).tobytes(), image_id),
                )
        _filter_match_rows(conn, database, keep_of, remap_of=remap_of, stats=stats)
        conn.execute("DELETE FROM two_view_geometries")
        conn.commit()
    return stats


def verify(database: str | Path, options: pycolmap.TwoViewGeometryOptions | None = None) -> None:
    """(Re-)run COLMAP's geometric verification on every matched pair without a geometry."""
    pycolmap.geometric_verification(
        str(database),
        two_view_geometry_options=options or pycolmap.TwoViewGeometryOptions(),
    )


def apply_masks(
    database: str | Path,
    masks_dir: str | Path,
    out: str | Path,
    *,
    overwrite: bool = False,
    verification: pycolmap.TwoViewGeometryOptions | None = None,
) -> Path:
    """Masked copy of an existing COLMAP database at ``out``; ``database`` is never modified.

    Keypoints in masked pixels go with their descriptors and matches, the rest
    are renumbered, and geometric verification runs again on the copy. Writes
    ``<out>.report.json`` beside it. Note: verification goes through pycolmap
    4.x, which adds its tables (rigs, frames) to the copy; COLMAP 3.8 still reads it
    (integration/test_colmap_cli.py).
    """
    database, out = Path(database), Path(out)
    if not database.is_file():
        raise ColmaskError(f"database not found: {database}")
    if out.resolve() == database.resolve():
        raise ColmaskError(f"output {out} is the input database; choose another -o")
    refuse_existing_file(out, overwrite=overwrite)
    with atomic_path(out) as tmp:
        shutil.copyfile(database, tmp)
        try:
            stats = remove_masked_keypoints(tmp, masks_dir)
        except ColmaskError as exc:  # name the user's database, not the copy being edited
            raise ColmaskError(str(exc).replace(str(tmp), str(database))) from exc
        verify(tmp, verification)
        with closing(sqlite3.connect(tmp)) as conn:
            verified = conn.execute(
                "SELECT COUNT(*) FROM two_view_geometries WHERE rows > 0"
            ).fetchone()[0]
        for suffix in ("-journal", "-wal", "-shm"):
            Path(f"{tmp}{suffix}").unlink(missing_ok=True)
    write_json(
        out.with_name(out.name + ".report.json"),
        {"database": database, "masks": Path(masks_dir), "out": out,
         **stats.as_dict(), "verified_pairs": verified},
    )
    return out
