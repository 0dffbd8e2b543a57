"""hi2gsloc-localize: localize every image of a folder against a map (DESIGN.md §3).

    hi2gsloc-localize --map MAP_DIR --images IMAGE_DIR --cameras CAMERAS_TXT --out RESULTS.jsonl
                      [--image-cameras FILE] [--prior PRIORS.txt --prior-radius R]
                      [--config overrides.yaml] [--device cpu|cuda]

Cameras (COLMAP cameras.txt, any supported model; distorted images are undistorted before localizing):
- exactly one camera in CAMERAS_TXT: it applies to every image;
- several cameras: ``--image-cameras FILE`` says which image uses which: either a COLMAP images.txt (its
  CAMERA_ID and NAME columns are used, poses ignored) or a plain list with one ``NAME CAMERA_ID`` per line
  (NAME relative to IMAGE_DIR, may contain spaces; '#' starts a comment). An image without a camera gets a
  "failed" line and the run goes on.
Priors (optional), one line per image, '#' comments: ``NAME X Y Z`` (camera position in the map frame) or
``NAME QW QX QY QZ TX TY TZ`` (COLMAP world-to-camera pose). Only landmarks within ``--prior-radius`` metres
(horizontal) of the prior are matched; images without a line get no prior.
Config: a YAML mapping of localize.pipeline.LocalizerConfig fields (optionally under a top-level ``localizer:``
key); unknown keys are an error.

Output: one JSON object per image and line (LocalizationResult.to_json_dict: name, status, reason, qvec, tvec,
stages, timings_ms, confidence), images in sorted name order, flushed after every line into a temporary file
next to RESULTS.jsonl that is renamed to it at the end — a RESULTS.jsonl that exists is complete.
Exit status: 0 when every image was processed (whatever its status), 2 for bad input (one line on stderr:
wrong map directory, map without landmarks, unreadable cameras/config/priors, no images), 1 for an unexpected
error during the run (the temporary file is removed).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

PROG = "hi2gsloc-localize"
IMAGE_EXTENSIONS = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp"}

log = logging.getLogger(PROG)


class InputError(ValueError):
    """A bad command-line input; the message names it (exit status 2)."""


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Localize every image of IMAGE_DIR against a Hi2-GSLoc map (sparse + dense + consistency "
        "gate) and write one JSON line per image.",
    )
    p.add_argument("--map", required=True, metavar="MAP_DIR", help="map directory (hi2gsloc-build-map output)")
    p.add_argument("--images", required=True, metavar="IMAGE_DIR", help="folder of query images (searched recursively)")
    p.add_argument("--cameras", required=True, metavar="CAMERAS_TXT",
                   help="COLMAP cameras.txt (one camera, or one per image)")
    p.add_argument("--out", required=True, metavar="RESULTS.jsonl", help="JSON lines output file")
    p.add_argument("--image-cameras", metavar="FILE",
                   help="image -> camera: COLMAP images.txt or 'NAME CAMERA_ID' lines")
    p.add_argument("--prior", metavar="PRIORS.txt",
                   help="per-image priors: 'NAME X Y Z' or 'NAME QW QX QY QZ TX TY TZ'")
    p.add_argument("--prior-radius", type=float, metavar="R", help="landmark radius around a prior in metres "
                   "(default: the config's prior_radius_m, else 100)")
    p.add_argument("--config", metavar="overrides.yaml", help="LocalizerConfig overrides (YAML mapping)")
    p.add_argument("--device", help="torch device (cpu, cuda); default: the config's")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="log per-image details")
    return p


# ---------------------------------------------------------------------------------------------- inputs
def list_images(image_dir: Path) -> list[str]:
    """Image files under image_dir (recursive), as sorted POSIX paths relative to it."""
    if not image_dir.is_dir():
        raise InputError(f"--images {image_dir}: not a directory")
    names = sorted(
        p.relative_to(image_dir).as_posix()
        for p in image_dir.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
    )
    if not names:
        raise InputError(f"--images {image_dir}: no image files ({', '.join(sorted(IMAGE_EXTENSIONS))})")
    return names


def _data_lines(path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield lineno, line


def read_cameras(path: Path) -> dict:
    from hi2gsloc_ros.formats.colmap import ColmapError, read_cameras_text

    if not path.is_file():
        raise InputError(f"--cameras {path}: no such file")
    try:
        cams = read_cameras_text(path)
    except (ColmapError, ValueError) as e:
        raise InputError(f"--cameras {path}: {e}") from None
    if not cams:
        raise InputError(f"--cameras {path}: no camera defined")
    return cams


def read_image_cameras(path: Path) -> dict[str, int]:
    """NAME -> CAMERA_ID from a COLMAP images.txt or a 'NAME CAMERA_ID' list (format detected per file: a first
    data line with >= 10 fields whose first 8 are numbers is COLMAP)."""
    if not path.is_file():
        raise InputError(f"--image-cameras {path}: no such file")
    lines = list(_data_lines(path))
    if not lines:
        return {}
    first = lines[0][1].split()
    is_colmap = False
    if len(first) >= 10:
        try:
            [float(t) for t in first[:9]]
            is_colmap = True
        except ValueError:
            pass
    if is_colmap:
        from hi2gsloc_ros.formats.colmap import ColmapError, read_images_text

        try:
            return {im.name: int(im.camera_id) for im in read_images_text(path).values()}
        except (ColmapError, ValueError) as e:
            raise InputError(f"--image-cameras {path}: {e}") from None
    out: dict[str, int] = {}
    for lineno, line in lines:
        tokens = line.split()
        name, cid = " ".join(tokens[:-1]), tokens[-1]
        try:
            out[name] = int(cid)
        except ValueError:
            raise InputError(f"--image-cameras {path}:{lineno}: expected 'NAME CAMERA_ID', got {line!r}") from None
        if not name:
            raise InputError(f"--image-cameras {path}:{lineno}: expected 'NAME CAMERA_ID', got {line!r}")
    return out


def read_priors(path: Path, radius: float | None):
    """NAME -> PosePrior (see the module docstring for the two line formats)."""
    from hi2gsloc_ros.geometry.poses import pose_from_qvec_tvec
    from hi2gsloc_ros.localize.pipeline import PosePrior

    if not path.is_file():
        raise InputError(f"--prior {path}: no such file")
    priors = {}
    for lineno, line in _data_lines(path):
        tokens = line.split()
        for n in (7, 3):  # the longest numeric tail decides the format; names may contain spaces
            if len(tokens) > n:
                try:
                    vals = np.array([float(t) for t in tokens[-n:]])
                except ValueError:
                    continue
                name = " ".join(tokens[:-n])
                try:
                    if n == 7:
                        priors[name] = PosePrior(T_cam_world=pose_from_qvec_tvec(vals[:4], vals[4:]), radius_m=radius)
                    else:
                        priors[name] = PosePrior(position=vals, radius_m=radius)
                except ValueError as e:
                    raise InputError(f"--prior {path}:{lineno}: {e}") from None
                break
        else:
            raise InputError(f"--prior {path}:{lineno}: expected 'NAME X Y Z' or 'NAME QW QX QY QZ TX TY TZ', "
                             f"got {line!r}")
    return priors


def read_config(path: Path | None, device: str | None):
    from hi2gsloc_ros.localize.pipeline import LocalizerConfig, LocalizerError

    d: dict = {}
    if path is not None:
        import yaml

        if not path.is_file():
            raise InputError(f"--config {path}: no such file")
        try:
            loaded = yaml.safe_load(path.read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError) as e:
            raise InputError(f"--config {path}: not readable YAML ({e})") from None
        if loaded is None:
            loaded = {}
        if isinstance(loaded, dict) and set(loaded) == {"localizer"} and isinstance(loaded["localizer"], dict):
            loaded = loaded["localizer"]
        if not isinstance(loaded, dict):
            raise InputError(f"--config {path}: expected a mapping of LocalizerConfig fields")
        d = loaded
    if device:
        d = {**d, "device": device}
    try:
        return LocalizerConfig.from_dict(d)
    except LocalizerError as e:
        raise InputError(f"--config {path}: {e}") from None


def read_image_rgb(path: Path) -> np.ndarray | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    return np.ascontiguousarray(img[:, :, ::-1])


# ------------------------------------------------------------------------------------------------- run
def _failed_line(name: str, reason: str) -> dict:
    from hi2gsloc_ros.localize.result import FAILED, LocalizationResult

    return LocalizationResult(FAILED, reason, None).to_json_dict(name)


def run(args) -> int:
    from hi2gsloc_ros.localize.pipeline import Localizer, LocalizerError
    from hi2gsloc_ros.map.store import MapError, MapStore

    image_dir = Path(args.images)
    out = Path(args.out)
    names = list_images(image_dir)
    cameras = read_cameras(Path(args.cameras))
    name_to_cam: dict[str, int] | None = None
    if args.image_cameras:
        name_to_cam = read_image_cameras(Path(args.image_cameras))
        unknown = sorted({c for c in name_to_cam.values() if c not in cameras})
        if unknown:
            raise InputError(f"--image-cameras {args.image_cameras}: camera id(s) {unknown} not in {args.cameras}")
    elif len(cameras) != 1:
        raise InputError(
            f"--cameras {args.cameras} defines {len(cameras)} cameras: pass --image-cameras (COLMAP images.txt or "
            f"'NAME CAMERA_ID' lines) to say which image uses which"
        )
    config = read_config(Path(args.config) if args.config else None, args.device)
    priors = {}
    if args.prior:
        radius = args.prior_radius if args.prior_radius is not None else (config.sparse.prior_radius_m or 100.0)
        if not radius > 0:
            raise InputError(f"--prior-radius must be > 0, got {radius}")
        priors = read_priors(Path(args.prior), radius)
    if not out.parent.is_dir():
        raise InputError(f"--out {out}: folder {out.parent} does not exist")
    try:
        store = MapStore(args.map)
        localizer = Localizer(store, config)
    except (MapError, LocalizerError) as e:
        raise InputError(f"--map {args.map}: {e}") from None

    single = next(iter(cameras.values())) if len(cameras) == 1 and name_to_cam is None else None
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    tmp = Path(tmp_name)
    counts = {"valid": 0, "unreliable": 0, "failed": 0}
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            it = names
            if not args.no_progress:
                from tqdm import tqdm

                it = tqdm(names, desc="localize", unit="img", file=sys.stderr)
            for name in it:
                rec = localize_one(localizer, image_dir, name, single, cameras, name_to_cam, priors.get(name))
                counts[rec["status"]] = counts.get(rec["status"], 0) + 1
                f.write(json.dumps(rec) + "\n")
                f.flush()
                if args.verbose:
                    log.info("%s: %s (%s)", name, rec["status"], rec["reason"])
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    print(f"{PROG}: {len(names)} images: {counts['valid']} valid, {counts['unreliable']} unreliable, "
          f"{counts['failed']} failed -> {out}", file=sys.stderr)
    return 0


def localize_one(localizer, image_dir: Path, name: str, single, cameras: dict, name_to_cam, prior) -> dict:
    """One image -> its JSON record; every per-image problem becomes a 'failed' record, never an exception."""
    if single is not None:
        camera = single
    else:
        cid = name_to_cam.get(name) if name_to_cam is not None else None
        if cid is None:
            return _failed_line(name, "no camera for this image in --image-cameras")
        camera = cameras[cid]
    img = read_image_rgb(image_dir / name)
    if img is None:
        return _failed_line(name, f"cannot read image {image_dir / name}")
    try:
        result = localizer.localize(img, camera, prior)
    except Exception as e:  # noqa: BLE001 - one bad image must not end the run; the reason is recorded
        log.exception("localizing %s failed", name)
        return _failed_line(name, f"internal error: {type(e).__name__}: {e}")
    return result.to_json_dict(name)


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    try:
        return run(args)
    except InputError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line, not a traceback, for the user
        print(f"{PROG}: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
