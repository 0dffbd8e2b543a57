"""Gaussian clouds and the Inria 3DGS PLY format.

``GaussianCloud`` holds raw (pre-activation) parameters exactly as 3DGS stores and optimises them:
log scales, opacity logits, unnormalised wxyz quaternions and spherical-harmonic coefficients. The activated
values are one call away (``scales()``, ``opacities()``, ``colors()``).

PLY layout (METHOD.md §10): binary little-endian, one element ``vertex``, every property float32, in the order
    x y z nx ny nz f_dc_0..2 f_rest_0..(3*(K-1)-1) opacity scale_0..2 rot_0..3 [loc_0..loc_{D-1}]
f_rest is channel-major: all higher-order coefficients of R, then of G, then of B. Every 3DGS viewer reads the
fields up to rot_3 and ignores the appended feature channels, which is what lets a map cell double as a scene
file. Feature-3DGS names its channels ``semantic_*``; the reader accepts both.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from hi2gsloc_ros.render.types import SH_C0

FEATURE_PREFIXES = ("loc_", "semantic_")
# Number of SH coefficients per channel for degrees 0..3.
_SH_COUNTS = {1: 0, 4: 1, 9: 2, 16: 3}


class GaussianFormatError(ValueError):
    """A Gaussian cloud or PLY file is malformed; the message names the file and the field."""


@dataclass
class GaussianCloud:
    """N Gaussians; all arrays numpy, float32 (features float16 or float32).

    means [N, 3]; quats [N, 4] wxyz, not necessarily normalised; log_scales [N, 3]; opacity_logits [N];
    sh [N, K, 3] with K = (degree + 1)^2 and sh[:, 0] the DC term; features [N, D] or None.
    """

    means: np.ndarray
    quats: np.ndarray
    log_scales: np.ndarray
    opacity_logits: np.ndarray
    sh: np.ndarray
    features: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.means = np.ascontiguousarray(self.means, dtype=np.float32)
        self.quats = np.ascontiguousarray(self.quats, dtype=np.float32)
        self.log_scales = np.ascontiguousarray(self.log_scales, dtype=np.float32)
        self.opacity_logits = np.ascontiguousarray(self.opacity_logits, dtype=np.float32)
        self.sh = np.ascontiguousarray(self.sh, dtype=np.float32)
        n = self.means.shape[0] if self.means.ndim == 2 else -1
        expected = {
            "means": (self.means, (n, 3)),
            "quats": (self.quats, (n, 4)),
            "log_scales": (self.log_scales, (n, 3)),
            "opacity_logits": (self.opacity_logits, (n,)),
        }
        for name, (arr, shape) in expected.items():
            if arr.shape != shape:
                raise GaussianFormatError(f"GaussianCloud.{name} must have shape {_shape_str(shape)}, got {arr.shape}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3 or self.sh.shape[1] not in _SH_COUNTS:
            raise GaussianFormatError(
                f"GaussianCloud.sh must have shape [N={n}, K, 3] with K in (1, 4, 9, 16), got {self.sh.shape}"
            )
        if self.features is not None:
            feats = np.asarray(self.features)
            # float16 is the compact storage format of the map; keep it, everything else becomes float32.
            feats = np.ascontiguousarray(feats, dtype=np.float16 if feats.dtype == np.float16 else np.float32)
            if feats.ndim != 2 or feats.shape[0] != n:
                raise GaussianFormatError(f"GaussianCloud.features must have shape [N={n}, D], got {feats.shape}")
            self.features = feats

    # --- sizes ---------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return _SH_COUNTS[self.sh.shape[1]]

    @property
    def feature_dim(self) -> int:
        """D, or 0 when the cloud has no features."""
        return 0 if self.features is None else int(self.features.shape[1])

    @property
    def nbytes(self) -> int:
        """Bytes held by the arrays (what a memory budget counts)."""
        arrays = (self.means, self.quats, self.log_scales, self.opacity_logits, self.sh, self.features)
        return int(sum(a.nbytes for a in arrays if a is not None))

    # --- activated values -----------------------------------------------------------------------------------
    def scales(self) -> np.ndarray:
        """[N, 3] standard deviations along the Gaussian's axes."""
        return np.exp(self.log_scales)

    def opacities(self) -> np.ndarray:
        """[N] opacities in (0, 1)."""
        return (1.0 / (1.0 + np.exp(-self.opacity_logits.astype(np.float64)))).astype(np.float32)

    def colors(self) -> np.ndarray:
        """[N, 3] view-independent RGB in [0, 1] from the DC coefficient."""
        return np.clip(0.5 + SH_C0 * self.sh[:, 0, :], 0.0, 1.0)

    # --- construction ---------------------------------------------------------------------------------------
    def subset(self, idx: np.ndarray | Sequence[int] | slice) -> GaussianCloud:
        """The Gaussians selected by idx (index array, boolean mask [N] or slice), as copies."""
        if not isinstance(idx, slice):
            idx = np.asarray(idx)
            if idx.dtype == bool and idx.shape != (len(self),):
                raise GaussianFormatError(f"boolean subset mask must have shape ({len(self)},), got {idx.shape}")
        return GaussianCloud(
            means=self.means[idx].copy(),
            quats=self.quats[idx].copy(),
            log_scales=self.log_scales[idx].copy(),
            opacity_logits=self.opacity_logits[idx].copy(),
            sh=self.sh[idx].copy(),
            features=None if self.features is None else self.features[idx].copy(),
        )

    @classmethod
    def empty(cls, sh_degree: int = 0, feature_dim: int | None = None, feature_dtype=np.float32) -> GaussianCloud:
        """A cloud with no Gaussians (e.g. the Gaussians of an empty view)."""
        if sh_degree not in (0, 1, 2, 3):
            raise GaussianFormatError(f"sh_degree must be 0..3, got {sh_degree}")
        k = (sh_degree + 1) ** 2
        return cls(
            means=np.zeros((0, 3)),
            quats=np.zeros((0, 4)),
            log_scales=np.zeros((0, 3)),
            opacity_logits=np.zeros((0,)),
            sh=np.zeros((0, k, 3)),
            features=None if feature_dim is None else np.zeros((0, feature_dim), dtype=feature_dtype),
        )

    @staticmethod
    def concat(clouds: Iterable[GaussianCloud]) -> GaussianCloud:
        """Concatenate clouds of the same SH degree and feature dimension (all with or all without features)."""
        clouds = list(clouds)
        if not clouds:
            raise GaussianFormatError("GaussianCloud.concat needs at least one cloud")
        first = clouds[0]
        for i, c in enumerate(clouds[1:], start=1):
            if c.sh.shape[1] != first.sh.shape[1]:
                raise GaussianFormatError(
                    f"GaussianCloud.concat: cloud {i} has SH degree {c.sh_degree}, cloud 0 has {first.sh_degree}"
                )
            if (c.features is None) != (first.features is None) or c.feature_dim != first.feature_dim:
                raise GaussianFormatError(
                    f"GaussianCloud.concat: cloud {i} has feature_dim {c.feature_dim}, cloud 0 has {first.feature_dim}"
                )
        features = None
        if first.features is not None:
            features = np.concatenate([c.features for c in clouds], axis=0)  # numpy promotes f16+f32 to f32
        return GaussianCloud(
            means=np.concatenate([c.means for c in clouds]),
            quats=np.concatenate([c.quats for c in clouds]),
            log_scales=np.concatenate([c.log_scales for c in clouds]),
            opacity_logits=np.concatenate([c.opacity_logits for c in clouds]),
            sh=np.concatenate([c.sh for c in clouds]),
            features=features,
        )


def rgb_to_sh_dc(rgb: np.ndarray) -> np.ndarray:
    """Inverse of ``colors()``: RGB [..., 3] in [0, 1] -> DC coefficients [..., 3]."""
    return (np.asarray(rgb, dtype=np.float32) - 0.5) / SH_C0


def _shape_str(shape: tuple) -> str:
    return "[" + ", ".join("N" if s == -1 else str(s) for s in shape) + "]"


def ply_property_names(sh_degree: int, feature_dim: int = 0, feature_prefix: str = "loc_") -> list[str]:
    """The Inria property order for a cloud of this SH degree and feature dimension."""
    k = (sh_degree + 1) ** 2
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * (k - 1))]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    names += [f"{feature_prefix}{i}" for i in range(feature_dim)]
    return names


def _indexed(names: Sequence[str], prefix: str) -> list[int]:
    """Sorted indices i of the properties named prefix + i."""
    pat = re.compile(re.escape(prefix) + r"(\d+)$")
    return sorted(int(m.group(1)) for n in names if (m := pat.match(n)))


def read_ply(path: str | os.PathLike) -> GaussianCloud:
    """Read an Inria-layout 3DGS PLY (any SH degree 0..3, optional loc_*/semantic_* features).

    Features come back as float32 [N, D]. Normals (nx ny nz) are optional since several exporters omit them.
    Raises GaussianFormatError naming the file and the offending property.
    """
    path = Path(path)
    try:
        ply = PlyData.read(str(path))
    except FileNotFoundError:
        raise GaussianFormatError(f"{path}: no such PLY file") from None
    except Exception as e:  # plyfile raises PlyParseError, ValueError, struct errors... for broken files
        raise GaussianFormatError(f"{path}: not a readable PLY file ({type(e).__name__}: {e})") from e
    if "vertex" not in [el.name for el in ply.elements]:
        raise GaussianFormatError(f"{path}: PLY file has no element 'vertex'")
    vertex = ply["vertex"].data
    names = list(vertex.dtype.names or ())

    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
    required += ["scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    for name in required:
        if name not in names:
            raise GaussianFormatError(f"{path}: missing vertex property '{name}'")

    rest = _indexed(names, "f_rest_")
    if rest != list(range(len(rest))):
        raise GaussianFormatError(f"{path}: f_rest_* properties are not numbered 0..{len(rest) - 1}: {rest}")
    if len(rest) % 3 != 0 or (len(rest) // 3 + 1) not in _SH_COUNTS:
        raise GaussianFormatError(
            f"{path}: {len(rest)} f_rest_* properties match no SH degree 0..3 (expected 0, 9, 24 or 45)"
        )

    feature_prefix = None
    feature_idx: list[int] = []
    for prefix in FEATURE_PREFIXES:
        idx = _indexed(names, prefix)
        if idx:
            if feature_prefix is not None:
                raise GaussianFormatError(f"{path}: both {feature_prefix}* and {prefix}* feature properties present")
            if idx != list(range(len(idx))):
                raise GaussianFormatError(f"{path}: {prefix}* properties are not numbered 0..{len(idx) - 1}")
            feature_prefix, feature_idx = prefix, idx

    def column(name: str) -> np.ndarray:
        col = np.asarray(vertex[name], dtype=np.float32)
        if not np.all(np.isfinite(col)):
            bad = int(np.flatnonzero(~np.isfinite(col))[0])
            raise GaussianFormatError(f"{path}: property '{name}' has a non-finite value at vertex {bad}")
        return col

    def columns(prop_names: Sequence[str]) -> np.ndarray:
        n = len(vertex)
        if not prop_names:
            return np.zeros((n, 0), dtype=np.float32)
        return np.stack([column(p) for p in prop_names], axis=1)

    n = len(vertex)
    k = len(rest) // 3 + 1
    dc = columns(["f_dc_0", "f_dc_1", "f_dc_2"])
    # Channel-major on disk: [N, 3 channels, K-1 coefficients] -> ours [N, K-1, 3].
    f_rest = columns([f"f_rest_{i}" for i in rest]).reshape(n, 3, k - 1).transpose(0, 2, 1)
    sh = np.concatenate([dc[:, None, :], f_rest], axis=1)
    features = None
    if feature_prefix is not None:
        features = columns([f"{feature_prefix}{i}" for i in feature_idx])
    return GaussianCloud(
        means=columns(["x", "y", "z"]),
        quats=columns(["rot_0", "rot_1", "rot_2", "rot_3"]),
        log_scales=columns(["scale_0", "scale_1", "scale_2"]),
        opacity_logits=column("opacity"),
        sh=sh,
        features=features,
    )


def write_ply(
    path: str | os.PathLike,
    cloud: GaussianCloud,
    feature_prefix: str = "loc_",
    include_features: bool = True,
) -> Path:
    """Write ``cloud`` as an Inria-layout binary little-endian PLY, atomically (temp file + os.replace).

    Normals are written as zeros (3DGS does the same). Features are appended as float32 ``{feature_prefix}i``
    unless ``include_features`` is False (the map store keeps them in a separate float16 file).
    Raises GaussianFormatError for non-finite values, so a file we write is always one we can read back.
    """
    path = Path(path)
    if not feature_prefix or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", feature_prefix):
        raise GaussianFormatError(f"feature_prefix must be an identifier prefix like 'loc_', got {feature_prefix!r}")
    feats = cloud.features if include_features else None
    d = 0 if feats is None else feats.shape[1]
    names = ply_property_names(cloud.sh_degree, d, feature_prefix)
    n = len(cloud)
    k = cloud.sh.shape[1]
    f_rest = cloud.sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1))  # ours [N,K-1,3] -> channel-major
    blocks = [cloud.means, np.zeros((n, 3), np.float32), cloud.sh[:, 0, :], f_rest,
              cloud.opacity_logits[:, None], cloud.log_scales, cloud.quats]
    if feats is not None:
        blocks.append(feats.astype(np.float32))
    values = np.concatenate(blocks, axis=1)
    if values.shape[1] != len(names):  # an internal consistency check of the layout code above
        raise AssertionError(f"PLY layout mismatch: {values.shape[1]} columns for {len(names)} properties")
    if not np.all(np.isfinite(values)):
        col = int(np.flatnonzero(~np.all(np.isfinite(values), axis=0))[0])
        raise GaussianFormatError(f"{path}: refusing to write non-finite values in property '{names[col]}'")

    # One contiguous float32 block reinterpreted as a structured array: no per-property copies.
    values = np.ascontiguousarray(values, dtype="<f4")
    vertex = values.view(np.dtype([(name, "<f4") for name in names])).reshape(n)
    ply = PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<")
    _atomic_write(path, ply.write)
    return path


def _atomic_write(path: Path, write_fn) -> None:
    """Call write_fn(file) on a temp file next to ``path``, fsync, then rename over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write_fn(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
