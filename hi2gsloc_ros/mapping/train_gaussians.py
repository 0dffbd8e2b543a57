"""Train an RGB 3D Gaussian Splatting scene from posed images (3DGS, Kerbl et al. 2023) on the CPU or CUDA.

Size: the trainer, its density control and its checkpoints share the optimizer state layout; they are one
unit (3DGS's train.py), kept together.

``train(model, image_dir, TrainConfig) -> TrainResult`` (``train_gaussians`` returns just the cloud):

- Images are undistorted with their ``CameraModel`` and resampled to ``long_edge`` (default 320 px: training
  cost grows with the pixel count and the CPU rasterizer is the bottleneck); the pinhole camera is scaled to
  match. Undistortion leaves border pixels without a source; a validity mask keeps them out of the loss.
- Initialisation from the SfM points: colour from the point RGB (SH DC), isotropic scale = RMS distance to the
  3 nearest neighbours (3DGS's ``distCUDA2``), opacity 0.1, identity rotation; isolated SfM outliers (kNN
  distance > ``drop_isolated`` × the median) are dropped and scales optionally capped (``init_scale_cap``),
  because one such point becomes a Gaussian hundreds of metres wide that biases every rendered depth; SH
  degree ``sh_degree`` (raised one degree every ``sh_degree_interval`` iterations, as 3DGS).
- Loss (1 − λ)·L1 + λ·(1 − SSIM), λ = 0.2, over valid pixels. Adam with the 3DGS learning rates: means
  1.6e-4 · extent decaying exponentially to 1.6e-6 · extent over the run, scales 5e-3, quaternions 1e-3,
  opacity 5e-2, SH DC 2.5e-3 (higher orders / 20). extent = 1.1 × the largest distance of a camera centre from
  their mean (3DGS's ``cameras_extent``).
- Adaptive density control every ``densify_every`` iterations between ``densify_from`` and ``densify_until``:
  Gaussians whose average view-space positional gradient (in NDC units, over the iterations they were
  visible) exceeds ``densify_grad_threshold`` are cloned when small (max scale ≤ ``percent_dense`` · extent)
  and split in two (scale / 1.6, positions sampled from the Gaussian) when large; Gaussians with opacity below
  ``prune_opacity`` or larger than ``prune_scale`` · extent are removed; opacities are reset to ≤ 0.01 every
  ``opacity_reset_every`` iterations. ``max_gaussians`` caps growth (the CPU budget) by densifying only the
  highest-gradient candidates.
  The view-space gradient: the CPU rasterizer does not expose its 2D means, but with u = fx·x/z + cx the
  camera-frame gradient's x component is (fx/z)·∂L/∂u, so ∂L/∂u = (z/fx)·(R ∂L/∂m)_x (and likewise v): exact
  for the part of the loss that moves with the projected centre, which is what the 3DGS criterion measures.
- Checkpoints every ``checkpoint_every`` iterations into ``checkpoint_dir`` (written to a temporary file and
  renamed, the last two kept); a run with the same checkpoint_dir resumes from the newest one. ``stop_after``
  ends a run early at that iteration (after checkpointing), without changing the schedule — an interrupted
  and resumed run follows the same schedule as an uninterrupted one.
- Progress: a tqdm bar (iteration, loss, PSNR, Gaussian count, ETA). Evaluation on held-out views:
  ``evaluate_views`` (PSNR / SSIM of renders at the views' poses against their undistorted images).

Rendering uses ``render.rasterizer.render``; with ``backend="auto"`` the backend follows ``device``: the
differentiable torch backend on the CPU, gsplat on CUDA when its check passes there, else the torch backend on
CUDA. ``train`` logs the choice with its reason and returns it (``TrainResult.backend``).
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from hi2gsloc_ros.formats.colmap import ColmapModel
from hi2gsloc_ros.geometry.camera import PinholeCamera
from hi2gsloc_ros.map.gaussians import GaussianCloud
from hi2gsloc_ros.mapping.ssim import psnr, ssim, ssim_map
from hi2gsloc_ros.render.rasterizer import choose_backend, render, sh_to_rgb
from hi2gsloc_ros.render.types import SH_C0

log = logging.getLogger(__name__)


class TrainError(ValueError):
    """Training cannot start or resume as asked; the message names the input and the problem."""


@dataclass
class TrainConfig:
    """Training settings; defaults are 3DGS's, with the schedule shortened for CPU budgets (see the module doc)."""

    iterations: int = 3000
    long_edge: int = 320  # training resolution (long image edge, px); 0 = the images' own size
    sh_degree: int = 0  # final SH degree (0..3)
    sh_degree_interval: int = 1000  # raise the active SH degree every this many iterations
    ssim_lambda: float = 0.2
    lr_means: float = 1.6e-4  # × extent
    lr_means_final: float = 1.6e-6  # × extent, reached at the last iteration
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity: float = 5e-2
    lr_sh: float = 2.5e-3  # DC; higher orders use lr_sh / 20
    init_opacity: float = 0.1
    # SfM outliers: drop points whose kNN distance exceeds this many times the median (0 = keep all). An isolated
    # point far below the ground otherwise becomes a Gaussian of its kNN size (270 m on Caliterra) that leaks
    # into the expected depth of every view through the not-yet-opaque surface.
    drop_isolated: float = 10.0
    init_scale_cap: float = 0.0  # clamp initial scales to this × the median kNN distance (0 = no cap)
    densify_from: int = 500
    densify_until: int = 15000
    densify_every: int = 100
    densify_grad_threshold: float = 2e-4  # NDC units (3DGS)
    percent_dense: float = 0.01  # clone below / split above this fraction of the extent
    prune_opacity: float = 0.005
    prune_scale: float = 0.1  # prune Gaussians larger than this fraction of the extent
    # First iteration of that size pruning; None = after the first opacity reset (3DGS).
    prune_big_from: int | None = None
    opacity_reset_every: int = 3000
    max_gaussians: int = 200_000
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    checkpoint_every: int = 500
    checkpoint_dir: str | None = None
    stop_after: int | None = None  # end this run at this iteration (checkpointed); None = run to `iterations`
    seed: int = 0
    device: str = "cpu"
    backend: str = "auto"  # rasterizer backend
    progress: bool = True
    progress_desc: str = "train"

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise TrainError(f"TrainConfig.iterations must be >= 1, got {self.iterations}")
        if not 0 <= self.sh_degree <= 3:
            raise TrainError(f"TrainConfig.sh_degree must be 0..3, got {self.sh_degree}")
        if self.long_edge < 0:
            raise TrainError(f"TrainConfig.long_edge must be >= 0, got {self.long_edge}")
        if not 0 < self.init_opacity < 1:
            raise TrainError(f"TrainConfig.init_opacity must be in (0, 1), got {self.init_opacity}")
        if self.checkpoint_every < 1 or self.densify_every < 1:
            raise TrainError("TrainConfig.checkpoint_every and densify_every must be >= 1")
        if self.stop_after is not None and self.stop_after < 0:
            raise TrainError(f"TrainConfig.stop_after must be >= 0 or None, got {self.stop_after}")

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    @classmethod
    def for_budget(cls, iterations: int, **overrides) -> TrainConfig:
        """3DGS's schedule compressed into ``iterations`` (a CPU budget of a few hundred): densify from 1/6 to
        7/10 of the run in ~15 steps, no opacity reset (a reset needs thousands of iterations to recover),
        isolated SfM points dropped, initial scales capped at 3 × the median kNN distance and oversized
        Gaussians pruned from the start. These are the settings of the recorded Caliterra run
        (benchmarks/results/caliterra.md); ``overrides`` replace any of them."""
        schedule = {"iterations": iterations, "densify_from": min(500, iterations // 6),
                    "densify_until": int(iterations * 0.7), "densify_every": max(25, iterations // 15),
                    "opacity_reset_every": 10 ** 9, "drop_isolated": 10.0, "init_scale_cap": 3.0,
                    "prune_big_from": 0, "checkpoint_every": 100}
        return cls(**{**schedule, **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class TrainView:
    """One training image at the training resolution: image [H, W, 3] float32 in [0, 1], mask [H, W] bool."""

    image_id: int
    name: str
    camera: PinholeCamera
    T_cam_world: np.ndarray
    image: torch.Tensor
    mask: torch.Tensor


@dataclass
class TrainResult:
    cloud: GaussianCloud
    start_iteration: int  # 0, or the checkpoint iteration this run resumed from
    iteration: int  # iteration reached (== config.iterations unless stop_after ended the run)
    seconds: float
    train_psnr: float  # mean PSNR over the training views at the end (nan when the run did no iterations)
    extent: float
    history: list[dict] = field(default_factory=list)  # {"iteration", "loss", "psnr", "num_gaussians"}
    backend: str = ""  # the rasterizer backend the training renders used, with why (BackendChoice.describe())


# ------------------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------------------
def training_size(width: int, height: int, long_edge: int) -> tuple[int, int]:
    """(w, h) with the long edge = long_edge (never upsampled; 0 keeps the size)."""
    if long_edge <= 0 or max(width, height) <= long_edge:
        return width, height
    s = long_edge / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def load_view(model: ColmapModel, image_id: int, image_dir: str | os.PathLike, long_edge: int,
              device: str = "cpu") -> TrainView:
    """Read, undistort and resample one image of the model (see TrainView)."""
    import cv2

    im = model.images[image_id]
    cam = model.cameras[im.camera_id]
    path = Path(image_dir) / im.name
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise TrainError(f"{path}: image missing or unreadable (model image {image_id})")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if rgb.shape[:2] != (cam.height, cam.width):
        raise TrainError(f"{path}: image is {rgb.shape[1]}x{rgb.shape[0]}, its camera {im.camera_id} is "
                         f"{cam.width}x{cam.height}")
    und, pin = cam.undistort_image(rgb)
    valid, _ = cam.undistort_image(np.full((cam.height, cam.width), 255, np.uint8))
    w, h = training_size(cam.width, cam.height, long_edge)
    if (w, h) != (cam.width, cam.height):
        und = cv2.resize(und, (w, h), interpolation=cv2.INTER_AREA)
        valid = cv2.resize(valid, (w, h), interpolation=cv2.INTER_AREA)
        pin = pin.scaled(w, h)
    img = torch.from_numpy(und.astype(np.float32) / 255.0).to(device)
    mask = torch.from_numpy(valid >= 254).to(device)  # pixels fully inside the source image
    return TrainView(image_id, im.name, pin, im.T_cam_world, img, mask)


def scene_extent(model: ColmapModel) -> float:
    """3DGS's cameras_extent: 1.1 × the largest distance of a camera centre from the centres' mean."""
    c = np.array([im.center for im in model.images.values()])
    r = float(np.linalg.norm(c - c.mean(0), axis=1).max()) if len(c) > 1 else 0.0
    return 1.1 * r if r > 0 else 1.0


def init_from_points(model: ColmapModel, sh_degree: int, init_opacity: float, drop_isolated: float = 0.0,
                     scale_cap: float = 0.0) -> GaussianCloud:
    """Gaussians at the SfM points (see the module doc); drop_isolated / scale_cap as in TrainConfig."""
    from scipy.spatial import cKDTree

    xyz = model.points_xyz()
    if len(xyz) < 4:
        raise TrainError(f"the COLMAP model has {len(xyz)} 3D points; at least 4 are needed to initialise")
    rgb = model.points_rgb().astype(np.float64) / 255.0
    d, _ = cKDTree(xyz).query(xyz, k=4)
    dist = np.sqrt(np.maximum((d[:, 1:] ** 2).mean(1), 1e-14))  # RMS of the 3 nearest, floored as 3DGS (1e-7²)
    med = float(np.median(dist))
    if drop_isolated > 0:
        keep = dist <= drop_isolated * med
        log.info("dropping %d isolated SfM points (kNN distance > %.3g)", int((~keep).sum()), drop_isolated * med)
        xyz, rgb, dist = xyz[keep], rgb[keep], dist[keep]
    if scale_cap > 0:
        dist = np.minimum(dist, scale_cap * med)
    n, k = len(xyz), (sh_degree + 1) ** 2
    sh = np.zeros((n, k, 3))
    sh[:, 0] = (rgb - 0.5) / SH_C0
    return GaussianCloud(
        means=xyz,
        quats=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        log_scales=np.log(np.repeat(dist[:, None], 3, 1)),
        opacity_logits=np.full(n, math.log(init_opacity / (1 - init_opacity))),
        sh=sh,
    )


# ------------------------------------------------------------------------------------------------------------
# The trainable model
# ------------------------------------------------------------------------------------------------------------
PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")


class GaussianParams:
    """Trainable tensors (leaf, requires_grad) with one Adam per group so density control can edit the state."""

    def __init__(self, cloud: GaussianCloud, config: TrainConfig, extent: float, device: str) -> None:
        self.config, self.extent, self.device = config, extent, device
        t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
        self.p = {
            "means": t(cloud.means), "quats": t(cloud.quats), "log_scales": t(cloud.log_scales),
            "opacity_logits": t(cloud.opacity_logits), "sh_dc": t(cloud.sh[:, :1]), "sh_rest": t(cloud.sh[:, 1:]),
        }
        for v in self.p.values():
            v.requires_grad_(True)
        lr = {"means": config.lr_means * extent, "quats": config.lr_quats, "log_scales": config.lr_scales,
              "opacity_logits": config.lr_opacity, "sh_dc": config.lr_sh, "sh_rest": config.lr_sh / 20.0}
        self.opt = torch.optim.Adam([{"params": [self.p[k]], "lr": lr[k], "name": k} for k in PARAM_NAMES],
                                    lr=0.0, eps=1e-15)
        self.reset_stats()

    def __len__(self) -> int:
        return int(self.p["means"].shape[0])

    def reset_stats(self) -> None:
        n = len(self)
        self.grad_accum = torch.zeros(n, device=self.device)
        self.grad_count = torch.zeros(n, device=self.device)

    def set_means_lr(self, it: int) -> None:
        c = self.config
        t = min(max(it / max(c.iterations, 1), 0.0), 1.0)
        lr = math.exp((1 - t) * math.log(c.lr_means) + t * math.log(c.lr_means_final)) * self.extent
        self.opt.param_groups[0]["lr"] = lr

    def cloud(self) -> GaussianCloud:
        with torch.no_grad():
            sh = torch.cat([self.p["sh_dc"], self.p["sh_rest"]], 1)
            return GaussianCloud(
                means=self.p["means"].cpu().numpy(), quats=self.p["quats"].cpu().numpy(),
                log_scales=self.p["log_scales"].cpu().numpy(), opacity_logits=self.p["opacity_logits"].cpu().numpy(),
                sh=sh.cpu().numpy(),
            )

    def colors(self, degree: int, camera_center: torch.Tensor) -> torch.Tensor:
        sh = torch.cat([self.p["sh_dc"], self.p["sh_rest"]], 1)
        if degree == 0:
            return torch.clamp(SH_C0 * sh[:, 0] + 0.5, min=0.0)
        d = self.p["means"] - camera_center
        d = d / d.norm(dim=1, keepdim=True).clamp(min=1e-12)
        return sh_to_rgb(sh, d, degree)

    # --- optimizer-state surgery ----------------------------------------------------------------------------
    def _replace(self, new: dict[str, torch.Tensor], keep: torch.Tensor | None, n_added: int) -> None:
        """Swap every parameter for ``new[name]`` = old[keep] (+ n_added appended rows); Adam moments follow
        the kept rows and start at zero for the appended ones."""
        for group in self.opt.param_groups:
            name = group["name"]
            old = group["params"][0]
            st = self.opt.state.pop(old, None)
            param = new[name].detach().clone().requires_grad_(True)
            if st:
                for key in ("exp_avg", "exp_avg_sq"):
                    m = st[key] if keep is None else st[key][keep]
                    st[key] = torch.cat([m, torch.zeros((n_added, *m.shape[1:]), dtype=m.dtype, device=m.device)])
                self.opt.state[param] = st
            group["params"][0] = param
            self.p[name] = param

    def prune(self, remove: torch.Tensor) -> None:
        keep = ~remove
        self._replace({k: v[keep] for k, v in self.p.items()}, keep, 0)
        self.grad_accum, self.grad_count = self.grad_accum[keep], self.grad_count[keep]

    def append(self, rows: dict[str, torch.Tensor]) -> None:
        n_add = int(rows["means"].shape[0])
        self._replace({k: torch.cat([self.p[k].detach(), rows[k]]) for k in self.p}, None, n_add)
        z = torch.zeros(n_add, device=self.device)
        self.grad_accum, self.grad_count = torch.cat([self.grad_accum, z]), torch.cat([self.grad_count, z])

    # --- adaptive density control ---------------------------------------------------------------------------
    @torch.no_grad()
    def densify_and_prune(self, prune_big: bool) -> dict:
        c = self.config
        grads = self.grad_accum / self.grad_count.clamp(min=1)
        scale_max = self.p["log_scales"].exp().max(1).values
        cand = grads >= c.densify_grad_threshold
        room = max(c.max_gaussians - len(self), 0)
        if int(cand.sum()) > room:  # CPU budget: densify the strongest candidates only
            idx = torch.nonzero(cand).squeeze(1)
            top = idx[torch.topk(grads[idx], room).indices] if room > 0 else idx[:0]
            cand = torch.zeros_like(cand)
            cand[top] = True
        small = scale_max <= c.percent_dense * self.extent
        clone, split = cand & small, cand & ~small
        n0 = len(self)
        rows = {k: v[clone].detach().clone() for k, v in self.p.items()}
        # Split: two children sampled from the parent Gaussian, scales / 1.6 (3DGS), parent removed below.
        si = torch.nonzero(split).squeeze(1)
        if len(si):
            s = self.p["log_scales"][si].exp()
            q = torch.nn.functional.normalize(self.p["quats"][si], dim=1)
            from hi2gsloc_ros.render.backend_torch import quat_to_rotmat

            R = quat_to_rotmat(q)
            for _ in range(2):
                offs = (R @ (torch.randn_like(s) * s)[:, :, None]).squeeze(2)
                child = {k: v[si].detach().clone() for k, v in self.p.items()}
                child["means"] = child["means"] + offs
                child["log_scales"] = torch.log(s / 1.6)
                for k in rows:
                    rows[k] = torch.cat([rows[k], child[k]])
        n_clone, n_split = int(clone.sum()), int(split.sum())
        if len(rows["means"]):
            self.append(rows)
        remove = torch.zeros(len(self), dtype=torch.bool, device=self.device)
        remove[:n0] = split  # split parents
        op = torch.sigmoid(self.p["opacity_logits"].detach())
        remove |= op < c.prune_opacity
        if prune_big:
            remove |= self.p["log_scales"].detach().exp().max(1).values > c.prune_scale * self.extent
        n_pruned = int(remove.sum()) - n_split
        if bool(remove.any()):
            self.prune(remove)
        self.reset_stats()
        return {"cloned": n_clone, "split": n_split, "pruned": n_pruned, "num_gaussians": len(self)}

    @torch.no_grad()
    def reset_opacity(self) -> None:
        cap = math.log(0.01 / 0.99)
        new = torch.minimum(self.p["opacity_logits"].detach(), torch.full_like(self.p["opacity_logits"], cap))
        self.p["opacity_logits"].copy_(new)
        st = self.opt.state.get(self.p["opacity_logits"])
        if st:
            st["exp_avg"].zero_()
            st["exp_avg_sq"].zero_()

    # --- checkpoints ----------------------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "params": {k: v.detach().cpu() for k, v in self.p.items()},
            "adam": {g["name"]: {k: (v.cpu() if torch.is_tensor(v) else v)
                                 for k, v in self.opt.state.get(g["params"][0], {}).items()}
                     for g in self.opt.param_groups},
            "grad_accum": self.grad_accum.cpu(), "grad_count": self.grad_count.cpu(),
        }

    def load_state(self, state: dict) -> None:
        for group in self.opt.param_groups:
            name = group["name"]
            old = group["params"][0]
            self.opt.state.pop(old, None)
            param = state["params"][name].to(self.device).clone().requires_grad_(True)
            group["params"][0] = param
            self.p[name] = param
            st = state["adam"].get(name) or {}
            if st:
                self.opt.state[param] = {k: (v.to(self.device) if torch.is_tensor(v) else v) for k, v in st.items()}
        self.grad_accum = state["grad_accum"].to(self.device)
        self.grad_count = state["grad_count"].to(self.device)


def _views_signature(views: Sequence[TrainView]) -> str:
    h = hashlib.sha256()
    for v in views:
        h.update(f"{v.image_id}:{v.name}:{v.camera.width}x{v.camera.height};".encode())
    return h.hexdigest()[:16]


def _checkpoint_paths(ckpt_dir: Path) -> list[Path]:
    return sorted(Path(p) for p in glob.glob(str(ckpt_dir / "ckpt_*.pt")))


def save_checkpoint(ckpt_dir: Path, it: int, params: GaussianParams, signature: str, rng_state, history) -> Path:
    """Atomic: written to a temporary file in the same folder, then renamed; keeps the two newest."""
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    path = ckpt_dir / f"ckpt_{it:07d}.pt"
    tmp = ckpt_dir / f".tmp-{os.getpid()}-{path.name}"
    torch.save({"iteration": it, "signature": signature, "state": params.state(), "rng": rng_state,
                "history": history}, tmp)
    os.replace(tmp, path)
    for old in _checkpoint_paths(ckpt_dir)[:-2]:
        old.unlink(missing_ok=True)
    return path


def latest_checkpoint(ckpt_dir: str | os.PathLike | None) -> Path | None:
    if not ckpt_dir or not Path(ckpt_dir).is_dir():
        return None
    paths = _checkpoint_paths(Path(ckpt_dir))
    return paths[-1] if paths else None


# ------------------------------------------------------------------------------------------------------------
# Training loop
# ------------------------------------------------------------------------------------------------------------
def _render_view(params: GaussianParams, view: TrainView, degree: int, backend: str, bg: torch.Tensor):
    p = params.p
    T = torch.as_tensor(view.T_cam_world, dtype=torch.float32, device=params.device)
    centre = -T[:3, :3].T @ T[:3, 3]
    return render(
        p["means"], p["quats"], p["log_scales"].exp(), torch.sigmoid(p["opacity_logits"]),
        camera=view.camera, viewmat=T, colors=params.colors(degree, centre), depth=False, visibility=True,
        background=bg, backend=backend,
    ), T


def train(model: ColmapModel, image_dir: str | os.PathLike, config: TrainConfig | None = None,
          image_ids: Sequence[int] | None = None) -> TrainResult:
    """Train Gaussians on the images ``image_ids`` of ``model`` (default: all). See the module doc."""
    from tqdm import tqdm

    config = config or TrainConfig()
    t_start = time.perf_counter()
    ids = list(model.images) if image_ids is None else [int(i) for i in image_ids]
    if not ids:
        raise TrainError("no training images: the model (or image_ids) is empty")
    # The backend the training renders really use (they need gradients), resolved once and passed on.
    choice = choose_backend(config.backend, needs_grad=True, device=config.device)
    log.info("training renders with the %s backend", choice.describe())
    views = [load_view(model, i, image_dir, config.long_edge, config.device) for i in ids]
    extent = scene_extent(model)
    init = init_from_points(model, config.sh_degree, config.init_opacity, config.drop_isolated, config.init_scale_cap)
    params = GaussianParams(init, config, extent, config.device)
    signature = _views_signature(views)
    gen = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    history: list[dict] = []
    start = 0
    ckpt_dir = Path(config.checkpoint_dir) if config.checkpoint_dir else None
    last = latest_checkpoint(ckpt_dir)
    if last is not None:
        ck = torch.load(last, map_location="cpu", weights_only=False)
        if ck.get("signature") != signature:
            raise TrainError(f"{last}: checkpoint was made for other training images (signature "
                             f"{ck.get('signature')} != {signature}); use another checkpoint_dir or delete it")
        params.load_state(ck["state"])
        start = int(ck["iteration"])
        gen.bit_generator.state = ck["rng"]["numpy"]
        torch.set_rng_state(ck["rng"]["torch"])
        history = list(ck.get("history", []))
        log.info("resuming from %s (iteration %d)", last, start)
    end = config.iterations if config.stop_after is None else min(config.iterations, config.stop_after)
    bg = torch.tensor(config.background, dtype=torch.float32, device=config.device)
    order: list[int] = []
    bar = tqdm(total=config.iterations, initial=start, desc=config.progress_desc, disable=not config.progress,
               dynamic_ncols=True, leave=False)
    ema_loss = ema_psnr = None
    it = start
    try:
        while it < end:
            it += 1
            params.set_means_lr(it)
            degree = min(config.sh_degree, (it - 1) // max(config.sh_degree_interval, 1))
            if not order:
                order = list(gen.permutation(len(views)))
            view = views[order.pop()]
            out, T = _render_view(params, view, degree, choice.name, bg)
            m = view.mask
            l1 = (out.rgb - view.image).abs()[m].mean()
            loss = (1 - config.ssim_lambda) * l1 + config.ssim_lambda * (1 - ssim(out.rgb, view.image, m))
            params.opt.zero_grad(set_to_none=True)
            loss.backward()
            with torch.no_grad():
                if config.densify_from <= it <= config.densify_until and params.p["means"].grad is not None:
                    # View-space positional gradient in NDC units (see the module doc).
                    g_cam = params.p["means"].grad @ T[:3, :3].T
                    z = (params.p["means"].detach() @ T[2, :3] + T[2, 3]).clamp(min=1e-6)
                    cam = view.camera
                    gu = g_cam[:, 0] * z / cam.fx * (0.5 * cam.width)
                    gv = g_cam[:, 1] * z / cam.fy * (0.5 * cam.height)
                    vis = out.visible
                    params.grad_accum[vis] += torch.sqrt(gu[vis] ** 2 + gv[vis] ** 2)
                    params.grad_count[vis] += 1
            params.opt.step()
            with torch.no_grad():
                lv = float(loss)
                pv = psnr(out.rgb.detach().clamp(0, 1), view.image, m)
                ema_loss = lv if ema_loss is None else 0.9 * ema_loss + 0.1 * lv
                ema_psnr = pv if ema_psnr is None else 0.9 * ema_psnr + 0.1 * pv
            if config.densify_from <= it <= config.densify_until and it % config.densify_every == 0:
                big_from = config.opacity_reset_every if config.prune_big_from is None else config.prune_big_from
                stats = params.densify_and_prune(prune_big=it > big_from)
                log.debug("iteration %d density control: %s", it, stats)
            if it % config.opacity_reset_every == 0 and it <= config.densify_until:
                params.reset_opacity()
            if it % 10 == 0 or it == end:
                history.append({"iteration": it, "loss": ema_loss, "psnr": ema_psnr, "num_gaussians": len(params)})
            bar.update(1)
            bar.set_postfix(loss=f"{ema_loss:.4f}", psnr=f"{ema_psnr:.2f}", n=len(params), refresh=False)
            if ckpt_dir is not None and (it % config.checkpoint_every == 0 or it == end):
                save_checkpoint(ckpt_dir, it, params, signature,
                                {"numpy": gen.bit_generator.state, "torch": torch.get_rng_state()}, history)
    finally:
        bar.close()
    cloud = params.cloud()
    train_psnr = float("nan")
    if it > start:
        train_psnr = evaluate_loaded(cloud, views, config.backend)["psnr"]
    return TrainResult(cloud=cloud, start_iteration=start, iteration=it, seconds=time.perf_counter() - t_start,
                       train_psnr=train_psnr, extent=extent, history=history, backend=choice.describe())


def train_gaussians(model: ColmapModel, image_dir: str | os.PathLike,
                    config: TrainConfig | None = None) -> GaussianCloud:
    """Train and return the RGB Gaussian cloud (features None). See ``train`` for the full result."""
    return train(model, image_dir, config).cloud


# ------------------------------------------------------------------------------------------------------------
# Evaluation
# ------------------------------------------------------------------------------------------------------------
@torch.no_grad()
def render_cloud_rgb(cloud: GaussianCloud, camera: PinholeCamera, T_cam_world: np.ndarray,
                     backend: str = "auto") -> torch.Tensor:
    """[H, W, 3] float32 RGB render (view-dependent SH evaluated at this camera), clamped to [0, 1]."""
    means = torch.from_numpy(cloud.means)
    T = torch.as_tensor(np.asarray(T_cam_world), dtype=torch.float32)
    if cloud.sh_degree == 0:
        colors = torch.from_numpy(cloud.colors())
    else:
        d = means - (-T[:3, :3].T @ T[:3, 3])
        colors = sh_to_rgb(torch.from_numpy(cloud.sh), d, cloud.sh_degree)
    out = render(means, torch.from_numpy(cloud.quats), torch.from_numpy(cloud.scales()),
                 torch.from_numpy(cloud.opacities()), camera=camera, viewmat=T, colors=colors, depth=False,
                 backend=backend)
    return out.rgb.clamp(0, 1).cpu()


def evaluate_loaded(cloud: GaussianCloud, views: Sequence[TrainView], backend: str = "auto") -> dict:
    """Mean PSNR (dB) and SSIM of renders against the views' images over their valid pixels, plus per view."""
    per = []
    for v in views:
        rgb = render_cloud_rgb(cloud, v.camera, v.T_cam_world, backend)
        img, m = v.image.cpu(), v.mask.cpu()
        per.append({"image_id": v.image_id, "name": v.name, "psnr": psnr(rgb, img, m),
                    "ssim": float(ssim_map(rgb, img)[m].mean())})
    if not per:
        return {"psnr": float("nan"), "ssim": float("nan"), "views": []}
    return {"psnr": float(np.mean([p["psnr"] for p in per])), "ssim": float(np.mean([p["ssim"] for p in per])),
            "views": per}


def evaluate_views(cloud: GaussianCloud, model: ColmapModel, image_dir: str | os.PathLike,
                   image_ids: Sequence[int], long_edge: int = 320, backend: str = "auto") -> dict:
    """PSNR / SSIM of ``cloud`` rendered at the poses of ``image_ids`` (e.g. held-out views, which must be in
    ``model``) against their undistorted images at the training resolution."""
    views = [load_view(model, i, image_dir, long_edge) for i in image_ids]
    return evaluate_loaded(cloud, views, backend)
