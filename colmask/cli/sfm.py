"""``colmask sfm IMAGES -o WORK [--masks MASKS]``: mask-constrained COLMAP SfM."""

from __future__ import annotations

import argparse
from pathlib import Path

from colmask.cli.common import add_output


def add_parser(subparsers) -> None:
    from colmask.sparse.reconstruct import PRESETS

    parser = subparsers.add_parser(
        "sfm", help="sparse reconstruction with COLMAP, masks applied to features and matches",
        description="COLMAP SfM through pycolmap with the paper's settings (preset 'paper' = "
        "Table A1: PINHOLE, single camera, SIFT 3200 px / 8192 features, sequential matching "
        "overlap 10 + quadratic, no loop detection, initial triangulation angle 16 deg). Masks "
        "(COLMAP naming, 0 = invalid) filter keypoints at extraction and matches before "
        "geometric verification. Writes WORK/database.db, WORK/sparse/0 (largest model), "
        "WORK/dense (undistorted workspace, masks in WORK/dense/masks), WORK/sfm_report.json "
        "and WORK/two_view_graph.png. Exits non-zero when nothing registers.",
    )
    parser.add_argument("images", type=Path, help="image folder (name order = temporal order)")
    add_output(parser, help="work folder")
    parser.add_argument("--masks", type=Path, help="mask folder (none = plain SfM)")
    parser.add_argument(
        "--camera-model", help="COLMAP camera model (default: the preset's, PINHOLE)"
    )
    parser.add_argument(
        "--camera-params", help="intrinsics in the model's order, px, e.g. 'fx,fy,cx,cy' for "
        "PINHOLE (default: estimated by COLMAP and refined)",
    )
    parser.add_argument(
        "--preset", choices=sorted(PRESETS), default="paper",
        help="named parameter set (default: paper = the paper's Table A1)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from colmask.files import output_lock
    from colmask.sparse.reconstruct import reconstruct

    with output_lock(args.out):
        work = reconstruct(
            args.images, args.out, masks=args.masks, preset=args.preset,
            camera_model=args.camera_model, camera_params=args.camera_params,
            overwrite=args.overwrite,
        )
    report = json.loads((work / "sfm_report.json").read_text())
    graph = report["two_view_graph"]
    print(f"registered {report['registered_images']}/{report['input_images']} images, "
          f"{report['points3D']} points, track {report['mean_track_length']:.3f}, "
          f"reprojection {report['mean_reprojection_error_px']:.3f} px, "
          f"SfM {report['sfm_seconds']:.1f} s")
    print(f"two-view graph: {graph['images']} images, {graph['components']} component(s), "
          f"{graph['verified_edges']} verified edges, weighted inlier ratio "
          f"{graph['weighted_inlier_ratio']}")
    print(f"report: {work / 'sfm_report.json'}")
    return 0
