"""Camera intrinsics.

``PinholeCamera`` is the undistorted camera every algorithm works with: pixel coordinates have their origin at
the top-left corner of the top-left pixel, so the centre of pixel (u, v) is (u + 0.5, v + 0.5) (gsplat's and
COLMAP's convention). The principal point is real (never forced to the image centre).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals):
            raise ValueError(f"camera intrinsics must be finite, got fx={self.fx} fy={self.fy} cx={self.cx} "
                             f"cy={self.cy}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> PinholeCamera:
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def scaled(self, width: int, height: int) -> PinholeCamera:
        """The same camera resampled to width x height (scales the pixel grid, corner-aligned)."""
        sx = width / self.width
        sy = height / self.height
        return PinholeCamera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height))

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> PinholeCamera:
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))


# ------------------------------------------------------------------------------------------------------------
# Distorted camera models (COLMAP's models and ROS CameraInfo).
#
# Pixel convention: every CameraModel uses COLMAP's (and PinholeCamera's) pixel coordinates, where the centre of
# pixel (u, v) is at (u + 0.5, v + 0.5). OpenCV and ROS CameraInfo put the centre of pixel (u, v) at (u, v), so
# their principal point is ours minus 0.5. This matters exactly where a pixel *grid* meets the maths: building
# remap tables for an image, and converting CameraInfo's K. Point-wise (un)distortion is pure maths and needs no
# shift as long as one convention is used throughout.
# ------------------------------------------------------------------------------------------------------------


class CameraModelError(ValueError):
    """A camera model or its parameters are invalid; the message names the field."""


# name -> (COLMAP model id, parameter names in COLMAP's order)
COLMAP_CAMERA_MODELS: dict[str, tuple[int, tuple[str, ...]]] = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "FULL_OPENCV": (6, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
}
# COLMAP models we recognise but do not implement (so the error can say "unsupported", not "unknown").
COLMAP_UNSUPPORTED_MODELS: dict[str, int] = {
    "OPENCV_FISHEYE": 5,
    "FOV": 7,
    "SIMPLE_RADIAL_FISHEYE": 8,
    "RADIAL_FISHEYE": 9,
    "THIN_PRISM_FISHEYE": 10,
    "RAD_TAN_THIN_PRISM_FISHEYE": 11,
}
COLMAP_MODEL_NAMES_BY_ID: dict[int, str] = {
    **{mid: name for name, (mid, _) in COLMAP_CAMERA_MODELS.items()},
    **{mid: name for name, mid in COLMAP_UNSUPPORTED_MODELS.items()},
}


class CameraModel:
    """A calibrated camera with optional lens distortion, parameters exactly as COLMAP orders them.

    ``params`` [P] float64 follow COLMAP_CAMERA_MODELS[model]. Distortion acts on normalised coordinates
    (x, y) = (X/Z, Y/Z) with COLMAP's formulas; pixels are fx * x_d + cx (COLMAP pixel convention, see above).
    Instances are immutable (params is read-only) and compare by value.
    """

    def __init__(self, model: str, width: int, height: int, params) -> None:
        if not isinstance(model, str) or model.upper() not in COLMAP_CAMERA_MODELS:
            if isinstance(model, str) and model.upper() in COLMAP_UNSUPPORTED_MODELS:
                raise CameraModelError(f"model: COLMAP camera model {model} is not supported "
                                       f"(supported: {', '.join(COLMAP_CAMERA_MODELS)})")
            raise CameraModelError(f"model: unknown camera model {model!r} "
                                   f"(supported: {', '.join(COLMAP_CAMERA_MODELS)})")
        self.model = model.upper()
        names = COLMAP_CAMERA_MODELS[self.model][1]
        try:
            p = np.array(params, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as e:
            raise CameraModelError(f"params: not a list of numbers for {self.model} ({e})") from None
        if p.shape[0] != len(names):
            raise CameraModelError(
                f"params: {self.model} takes {len(names)} parameters ({' '.join(names)}), got {p.shape[0]}"
            )
        for name, v in zip(names, p):
            if not np.isfinite(v):
                raise CameraModelError(f"params.{name}: must be finite, got {v}")
        for name, v in zip(names, p):
            if name in ("f", "fx", "fy") and v <= 0:
                raise CameraModelError(f"params.{name}: focal length must be positive, got {v}")
        try:
            w, h = int(width), int(height)
        except (TypeError, ValueError):
            raise CameraModelError(f"width/height: must be integers, got {width!r}x{height!r}") from None
        if w <= 0 or h <= 0 or w != width or h != height:
            raise CameraModelError(f"width/height: image size must be positive integers, got {width}x{height}")
        self.width, self.height = w, h
        p.setflags(write=False)
        self.params = p
        self._maps: tuple[np.ndarray, np.ndarray] | None = None  # cached (map_x, map_y) for undistort_image

    # --- construction ---------------------------------------------------------------------------------------
    @classmethod
    def from_pinhole(cls, camera: PinholeCamera) -> CameraModel:
        return cls("PINHOLE", camera.width, camera.height, [camera.fx, camera.fy, camera.cx, camera.cy])

    @classmethod
    def from_camera_info(cls, width: int, height: int, distortion_model: str, d, k) -> CameraModel:
        """From ROS sensor_msgs/CameraInfo fields: k = row-major 3x3 K (9 values), d = distortion coefficients.

        plumb_bob d = (k1, k2, t1, t2, k3) -> OPENCV (k3 == 0) or FULL_OPENCV; rational_polynomial d =
        (k1, k2, t1, t2, k3, k4, k5, k6) -> FULL_OPENCV; an empty model or empty / all-zero d -> PINHOLE.
        K's principal point is in ROS/OpenCV pixel coordinates and is shifted by +0.5 to ours.
        """
        k = np.asarray(k, dtype=np.float64).reshape(-1)
        d = np.asarray(d, dtype=np.float64).reshape(-1)
        if k.shape[0] != 9:
            raise CameraModelError(f"k: CameraInfo K must have 9 values, got {k.shape[0]}")
        if not np.all(np.isfinite(k)):
            raise CameraModelError(f"k: CameraInfo K must be finite, got {k.tolist()}")
        if not np.all(np.isfinite(d)):
            raise CameraModelError(f"d: CameraInfo distortion must be finite, got {d.tolist()}")
        if k[0] == 0:
            raise CameraModelError("k[0]: CameraInfo K[0] (fx) is 0, i.e. the camera is uncalibrated")
        if k[4] == 0:
            raise CameraModelError("k[4]: CameraInfo K[4] (fy) is 0, i.e. the camera is uncalibrated")
        if k[1] != 0:
            raise CameraModelError(f"k[1]: skewed intrinsics are not supported, K[1] = {k[1]}")
        if not (k[3] == 0 and k[6] == 0 and k[7] == 0 and k[8] == 1):
            raise CameraModelError(f"k: CameraInfo K must be [fx 0 cx; 0 fy cy; 0 0 1], got {k.tolist()}")
        fx, fy, cx, cy = k[0], k[4], k[2] + 0.5, k[5] + 0.5
        dm = (distortion_model or "").strip().lower()
        if dm not in ("", "plumb_bob", "rational_polynomial"):
            raise CameraModelError(
                f"distortion_model: {distortion_model!r} is not supported (use plumb_bob or rational_polynomial)"
            )
        if d.size == 0 or not np.any(d):
            return cls("PINHOLE", width, height, [fx, fy, cx, cy])
        if dm == "":
            raise CameraModelError(f"distortion_model: empty, but d has {d.size} non-zero coefficients")
        expected = 5 if dm == "plumb_bob" else 8
        if d.size != expected:
            raise CameraModelError(f"d: {dm} takes {expected} coefficients, got {d.size}")
        if dm == "plumb_bob" and d[4] == 0:
            return cls("OPENCV", width, height, [fx, fy, cx, cy, *d[:4]])
        full = np.zeros(8)
        full[: d.size] = d
        return cls("FULL_OPENCV", width, height, [fx, fy, cx, cy, *full])

    def to_camera_info(self) -> tuple[str, list[float], list[float]]:
        """(distortion_model, d, k) for a ROS CameraInfo; inverse of from_camera_info (principal point -0.5)."""
        fx, fy, cx, cy = self.fx, self.fy, self.cx - 0.5, self.cy - 0.5
        k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
        c = np.zeros(8)
        coeffs = self.opencv_dist_coeffs()
        c[: coeffs.size] = coeffs
        if not np.any(c[5:]):  # no rational denominator: plumb_bob's (k1, k2, t1, t2, k3) says it all
            return "plumb_bob", [float(v) for v in c[:5]], k
        return "rational_polynomial", [float(v) for v in c], k

    @classmethod
    def from_dict(cls, d: dict) -> CameraModel:
        try:
            return cls(d["model"], d["width"], d["height"], d["params"])
        except KeyError as e:
            raise CameraModelError(f"{e.args[0]}: missing in camera dict {d!r}") from None

    def to_dict(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height,
                "params": [float(v) for v in self.params]}

    # --- intrinsics -----------------------------------------------------------------------------------------
    @property
    def model_id(self) -> int:
        return COLMAP_CAMERA_MODELS[self.model][0]

    @property
    def param_names(self) -> tuple[str, ...]:
        return COLMAP_CAMERA_MODELS[self.model][1]

    @property
    def fx(self) -> float:
        return float(self.params[0])

    @property
    def fy(self) -> float:
        return float(self.params[0] if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else self.params[1])

    @property
    def cx(self) -> float:
        return float(self.params[1] if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else self.params[2])

    @property
    def cy(self) -> float:
        return float(self.params[2] if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else self.params[3])

    @property
    def K(self) -> np.ndarray:
        return self.pinhole().K

    def opencv_dist_coeffs(self) -> np.ndarray:
        """OpenCV's distCoeffs (k1, k2, p1, p2[, k3, k4, k5, k6]) equivalent to this model's distortion."""
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            return np.zeros(4)
        if self.model == "SIMPLE_RADIAL":
            return np.array([p[3], 0.0, 0.0, 0.0])
        if self.model == "RADIAL":
            return np.array([p[3], p[4], 0.0, 0.0])
        if self.model == "OPENCV":
            return p[4:8].copy()
        return p[4:12].copy()  # FULL_OPENCV: k1 k2 p1 p2 k3 k4 k5 k6, OpenCV's 8-coefficient order

    @property
    def is_distorted(self) -> bool:
        return bool(np.any(self.opencv_dist_coeffs() != 0))

    def pinhole(self) -> PinholeCamera:
        """The undistorted target camera: same K and size, no distortion."""
        return PinholeCamera(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same lens on an image resampled to width x height (corner-aligned, like PinholeCamera.scaled).

        Distortion lives in normalised coordinates, so only fx, fy, cx, cy change. A one-focal model scaled
        anisotropically becomes the equivalent two-focal model (PINHOLE or OPENCV), which is exact.
        """
        sx, sy = width / self.width, height / self.height
        model, p = self.model, self.params.copy()
        if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            if sx == sy:
                p[0] *= sx
                p[1] *= sx
                p[2] *= sy
                return CameraModel(model, width, height, p)
            if model == "SIMPLE_PINHOLE":
                model, p = "PINHOLE", np.array([p[0], p[0], p[1], p[2]])
            else:
                model, p = "OPENCV", np.array([self.fx, self.fy, self.cx, self.cy, *self.opencv_dist_coeffs()])
        p[[0, 2]] *= sx
        p[[1, 3]] *= sy
        return CameraModel(model, width, height, p)

    def to_colmap_params(self) -> np.ndarray:
        return self.params.copy()

    def to_colmap_line(self, camera_id: int) -> str:
        """A cameras.txt line; repr() keeps every float bit so text round-trips are exact."""
        return " ".join([str(int(camera_id)), self.model, str(self.width), str(self.height)]
                        + [repr(float(v)) for v in self.params])

    # --- (un)distortion -------------------------------------------------------------------------------------
    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates xy [N, 2] -> distorted [N, 2] (COLMAP's formulas)."""
        xy = np.asarray(xy, dtype=np.float64)
        x, y = xy[..., 0], xy[..., 1]
        p = self.params
        r2 = x * x + y * y
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            return xy.copy()
        if self.model == "SIMPLE_RADIAL":
            radial = 1.0 + p[3] * r2
            return np.stack([x * radial, y * radial], axis=-1)
        if self.model == "RADIAL":
            radial = 1.0 + p[3] * r2 + p[4] * r2 * r2
            return np.stack([x * radial, y * radial], axis=-1)
        k1, k2, p1, p2 = p[4:8]
        if self.model == "OPENCV":
            radial = 1.0 + k1 * r2 + k2 * r2 * r2
        else:
            k3, k4, k5, k6 = p[8:12]
            radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y)
        return np.stack([xd, yd], axis=-1)

    def undistort_normalized(self, xy_d: np.ndarray, max_iterations: int = 100, tol: float = 1e-15) -> np.ndarray:
        """Distorted normalised coordinates [N, 2] -> undistorted [N, 2], by Newton's method.

        OpenCV's undistortPoints runs a fixed 5 fixed-point iterations, which is not accurate enough for strong
        distortion; Newton with a central-difference Jacobian converges to ~1e-15 in a handful of steps.
        Points where the distortion is not invertible (beyond the lens's fold-over radius) come back NaN.
        """
        xy_d = np.asarray(xy_d, dtype=np.float64)
        shape = xy_d.shape
        target = xy_d.reshape(-1, 2)
        if not self.is_distorted:
            return xy_d.copy()
        xy = target.copy()
        h = 1e-7
        ex, ey = np.array([h, 0.0]), np.array([0.0, h])
        for _ in range(max_iterations):
            r = self.distort_normalized(xy) - target
            jx = (self.distort_normalized(xy + ex) - self.distort_normalized(xy - ex)) / (2 * h)
            jy = (self.distort_normalized(xy + ey) - self.distort_normalized(xy - ey)) / (2 * h)
            a, b, c, d = jx[:, 0], jy[:, 0], jx[:, 1], jy[:, 1]
            det = a * d - b * c
            with np.errstate(divide="ignore", invalid="ignore"):
                step = np.stack([(d * r[:, 0] - b * r[:, 1]) / det, (a * r[:, 1] - c * r[:, 0]) / det], axis=-1)
            xy = xy - step
            if np.all(~np.isfinite(step) | (np.abs(step) <= tol * (1.0 + np.abs(xy)))):
                break
        residual = np.abs(self.distort_normalized(xy) - target).max(axis=-1)
        xy[~(residual < 1e-9)] = np.nan
        return xy.reshape(shape)

    def distort_points(self, uv: np.ndarray) -> np.ndarray:
        """Pixels of the undistorted pinhole image [N, 2] -> pixels of this (distorted) camera [N, 2]."""
        uv = np.asarray(uv, dtype=np.float64)
        xy = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)
        return self._to_pixels(self.distort_normalized(xy))

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Pixels of this (distorted) camera [N, 2] -> pixels of the undistorted pinhole image (same K) [N, 2]."""
        uv = np.asarray(uv, dtype=np.float64)
        xy_d = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)
        return self._to_pixels(self.undistort_normalized(xy_d))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points [N, 3] -> distorted pixels [N, 2]; points with z <= 0 give NaN."""
        pts = np.asarray(points_cam, dtype=np.float64)
        z = pts[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pts[..., :2] / np.where(z > 0, z, np.nan)[..., None]
        return self._to_pixels(self.distort_normalized(xy))

    def _to_pixels(self, xy: np.ndarray) -> np.ndarray:
        return np.stack([self.fx * xy[..., 0] + self.cx, self.fy * xy[..., 1] + self.cy], axis=-1)

    def undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap tables [H, W] float32 (OpenCV pixel coordinates) from the pinhole image into this image."""
        if self._maps is None:
            import cv2  # imported here: only image undistortion needs OpenCV

            # OpenCV's grids have pixel centres at integers: shift our principal point by -0.5 for both the
            # source and the target camera, so destination pixel i (our coordinate i + 0.5) samples the source
            # at OpenCV coordinate (our coordinate - 0.5).
            K_cv = self.K.copy()
            K_cv[0, 2] -= 0.5
            K_cv[1, 2] -= 0.5
            self._maps = cv2.initUndistortRectifyMap(
                K_cv, self.opencv_dist_coeffs(), None, K_cv, (self.width, self.height), cv2.CV_32FC1
            )
        return self._maps

    def undistort_image(self, img: np.ndarray) -> tuple[np.ndarray, PinholeCamera]:
        """img [H, W] or [H, W, C] (any cv2 dtype) taken by this camera -> (undistorted image, its PinholeCamera).

        The target keeps this camera's K and size; target pixels whose source falls outside the image are 0.
        """
        img = np.asarray(img)
        if img.shape[:2] != (self.height, self.width):
            raise CameraModelError(
                f"img: image is {img.shape[1]}x{img.shape[0]}, camera is {self.width}x{self.height}"
            )
        if not self.is_distorted:
            return img.copy(), self.pinhole()
        import cv2

        map_x, map_y = self.undistort_maps()
        out = cv2.remap(img, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return out, self.pinhole()

    # --- value semantics ------------------------------------------------------------------------------------
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return (self.model, self.width, self.height) == (other.model, other.width, other.height) and bool(
            np.array_equal(self.params, other.params)
        )

    def __hash__(self) -> int:
        return hash((self.model, self.width, self.height, self.params.tobytes()))

    def __repr__(self) -> str:
        return f"CameraModel({self.model!r}, {self.width}, {self.height}, {[float(v) for v in self.params]})"
