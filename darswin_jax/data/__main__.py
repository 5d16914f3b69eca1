"""Command line for the data: `python -m darswin_jax.data generate|floor|testsets|info`.

generate   render and cache the built-in procedural panoramas (shows progress and the time per panorama)
testsets   build and cache the 21 fixed-ξ test sets of a source
floor      the image-blind floor (best constant, per-pixel mean) on a fixed-ξ test set, as JSON
info       a source's size, split and cache location
fisheye-folder   render built-in scenes through a published camera calibration into a native fisheye folder:
           --camera kitti360-02|kitti360-03|woodscape-fv|opencv:FILE|kb:K1,K2,K3,K4 --out DIR [--sparse FRACTION]
Use --data PATH for a real panorama folder instead of the procedural scenes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from darswin_jax.data.procedural import DEFAULT_STYLE, PANORAMAS, SCENE_STYLES

FISHEYE_IMAGES = 20  # fisheye-folder's default image count


def _source(args, *, progress: bool = True):
    from darswin_jax.data import open_source

    if args.data:
        return open_source(args.data, split_seed=args.split_seed, cache=args.cache, progress=progress)
    return open_source(
        None,
        count=args.count,
        height=args.height,
        seed=args.seed,
        style=args.style,
        split_seed=args.split_seed,
        cache=args.cache,
        progress=progress,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m darswin_jax.data",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", choices=["generate", "testsets", "floor", "info", "fisheye-folder"])
    parser.add_argument("--data", default=None, help="a real panorama folder (default: built-in procedural scenes)")
    parser.add_argument(
        "--count",
        type=int,
        default=None,
        help=f"procedural panoramas (default {PANORAMAS}); fisheye-folder: images (default {FISHEYE_IMAGES})",
    )
    parser.add_argument("--height", type=int, default=512, help="procedural panorama height; width = 2 x height")
    parser.add_argument("--seed", type=int, default=0, help="procedural scene seed")
    parser.add_argument(
        "--style", choices=SCENE_STYLES, default=DEFAULT_STYLE, help=f"built-in scene style (default {DEFAULT_STYLE})"
    )
    parser.add_argument("--split-seed", type=int, default=0, help="seed of the 85/15 train/test split")
    parser.add_argument("--cache", default=None, help="cache dir (default $DARSWIN_CACHE or ~/.cache/darswin_jax)")
    parser.add_argument("--xi", type=float, default=0.6, help="test ξ of the floor (default 0.6)")
    parser.add_argument("--render-size", type=int, default=512, help="fisheye render resolution before the resize")
    parser.add_argument("--size", type=int, default=64, help="fisheye output size")
    fish = parser.add_argument_group("fisheye-folder")
    fish.add_argument(
        "--camera",
        default=None,
        help="kitti360-02, kitti360-03 (KITTI-360's MEI calibrations), woodscape-fv (WoodScape's front camera), "
        "opencv:FILE (an OpenCV fisheye calibration) or a lens spec such as kb:K1,K2,K3,K4 (175° inscribed)",
    )
    fish.add_argument("--out", default=None, help="the folder to write")
    fish.add_argument("--sparse", type=float, default=None, help="keep this fraction of the depth pixels (LiDAR-like)")
    fish.add_argument(
        "--sparse-pattern", choices=["random", "lines"], default="random",
        help="random pixels, or lines of constant elevation as a spinning LiDAR's beams",
    )  # fmt: skip
    fish.add_argument("--scale", type=float, default=1.0, help="resize the camera (and its calibration) by this")
    fish.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                      help="image size for a lens spec (default 640 x 640) or an OpenCV file without one")  # fmt: skip
    fish.add_argument("--panorama-height", type=int, default=512, help="height of the scenes' panoramas")
    fish.add_argument("--calib-per-image", action="store_true", help="one calibration per image (calib/NAME.*)")
    fish.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    if args.command != "fisheye-folder" and args.count is None:
        args.count = PANORAMAS
    if args.command == "fisheye-folder":
        from darswin_jax.data.fisheye_synth import write_fisheye_folder

        if args.camera is None or args.out is None:
            print("python -m darswin_jax.data fisheye-folder: error: needs --camera and --out", file=sys.stderr)
            return 2
        count = FISHEYE_IMAGES if args.count is None else args.count
        try:
            summary = write_fisheye_folder(
                args.camera, args.out, count=count, seed=args.seed, sparse=args.sparse,
                sparse_pattern=args.sparse_pattern, scale=args.scale, image_size=args.image_size,
                panorama_height=args.panorama_height, calib_per_image=True if args.calib_per_image else None,
                style=args.style, progress=not args.no_progress,
            )  # fmt: skip
        except (ValueError, FileNotFoundError) as err:
            print(f"python -m darswin_jax.data fisheye-folder: error: {err}", file=sys.stderr)
            return 2
        summary["seconds"] = round(time.perf_counter() - start, 2)
        print(json.dumps(summary))
        return 0
    if args.command == "generate":
        src = _source(args)
        seconds = src.generation_seconds if hasattr(src, "generation_seconds") else 0.0
        new = "cached already" if not seconds else f"{seconds:.1f} s"
        print(
            json.dumps(
                {
                    "panoramas": len(src),
                    "directory": str(getattr(src, "directory", "")),
                    "generation": new,
                    "seconds_per_panorama": (seconds or 0) / max(len(src), 1),
                }
            )
        )
    elif args.command == "testsets":
        from darswin_jax.data import test_sets

        src = _source(args)
        sets = test_sets(src, size=args.size, render_size=args.render_size, cache=args.cache)
        print(
            json.dumps(
                {
                    "sets": len(sets),
                    "images_per_set": len(next(iter(sets.values()))["xi"]),
                    "seconds": round(time.perf_counter() - start, 2),
                }
            )
        )
    elif args.command == "floor":
        from darswin_jax.data.floor import image_blind_floor

        src = _source(args)
        out = image_blind_floor(src, xi=args.xi, size=args.size, render_size=args.render_size, cache=args.cache)
        out["source"] = src.key
        print(json.dumps(out, indent=1))
    else:
        src = _source(args)
        print(
            json.dumps(
                {
                    "key": src.key,
                    "panoramas": len(src),
                    "train": len(src.split_indices("train")),
                    "test": len(src.split_indices("test")),
                }
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
