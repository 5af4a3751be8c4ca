"""Optimisation: splats fitted to posed frames, as 3D Gaussian splatting does it (Kerbl et al. 2023),
and scored on frames held out of it.

- **What is fitted**: starting from the given splats (their opacity raised to at least
  ``opacity_floor``, 3DGS's initial 0.1: the method's density-normalised opacities of a sparse
  SfM cloud are mostly near 0, where the logit's gradient vanishes), the splats' centres, log-scales, rotations, opacity logits and colours (the
  SH DC term, and degree 1 when ``sh_degree`` = 1), with Adam, one learning rate per group: 3DGS's
  for centres (1.6e-4 × the cameras' extent, decaying exponentially to 1 % over the steps) and
  rotations (1e-3); for scales, opacities and colours 1e-2, 5e-2 and 1e-2 — 2×, 1× (its first
  release) and 4× 3DGS's, for schedules of hundreds of steps rather than 30,000 (chosen on lund's
  held-out frames, see the README's measures).
- **Against what**: RGB photos (0–1), or radiometric frames in °C. Temperatures are fitted as
  temperatures: each frame's °C are mapped to 0–1 over the training frames' span (min … max) and
  the splats carry that one channel; the optimised splats keep °C per splat (``temperature``)
  and are coloured from it (``initialise``'s ``thermal`` colouring). Pixels that are unknown (NaN:
  outside an undistorted photo, no reading) take no part in loss or score.
- **Loss**: (1 − λ) L1 + λ (1 − SSIM), λ = 0.2, with SSIM from ``pytorch_msssim`` (11-px Gaussian
  window, σ 1.5, as 3DGS).
- **Densification and pruning** (3DGS's adaptive density control): the image-space gradient of
  each splat's centre (in 3DGS's NDC units: px × W/2, H/2) is averaged over the steps that see it;
  every ``densify_every`` (50) steps between ``densify_from`` (50) and ``densify_until`` × steps, splats
  above ``grad_threshold`` are cloned when small (largest scale ≤ ``dense_fraction`` × extent) or
  split in two (centres drawn from the splat, scales / 1.6) when large; splats fainter than
  ``prune_opacity`` or larger than ``prune_scale`` × extent are removed (3DGS's pruning; the large
  ones would cover whole frames and cost every pixel a pair); at most ``max_splats`` splats. Adam's moments follow the splats
  (new ones start at zero). 3DGS's periodic opacity reset is not done (schedules here are short).
- **Schedule**: one training frame per step, frames in a seeded order (a frame that sees no splat
  or knows no pixel is a step without an update); at most ``steps`` steps and
  (when ``seconds`` > 0) at most that wall time — the result says which ended it. For a seed and
  a step bound every run takes the same frames and densifies the same splats, and the values agree
  to float32 rounding (torch's multi-threaded sums are not bit-reproducible); a time bound can end
  it at a different step.
- **Scores** (``held_out_scores``): every ``holdout_every``-th frame (by name, from the first) is
  held out and only scored: PSNR (dB, peak 1 for RGB, the span for °C) and SSIM of the optimised
  splats (alpha compositing) and of the method's init-only render (the initial splats, normalised
  compositing) — both over the frame's known pixels, on the same frames at the same resolution,
  pixels no splat reaches taking the training frames' mean colour in both.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import torch

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError
from gaussianfusion_core.splat.frames import PosedFrame
from gaussianfusion_core.splat.gaussians import SH_C0, SH_REST, Splats, logit, quaternion_to_rotation, small_matmul
from gaussianfusion_core.splat.initialise import recoloured
from gaussianfusion_core.splat.rasterise import Gaussians, render
from gaussianfusion_core.splat.schedule import OptimiseParams
from gaussianfusion_core.threads import torch_threads

SPLIT_SHRINK = 1.6


@dataclass(frozen=True)
class FrameValues:
    """How frame values map to the 0–1 the splats are fitted in: ``low`` + ``span`` × value;
    ``kind`` ``rgb`` (low 0, span 1) or ``thermal`` (°C)."""

    kind: str
    low: float = 0.0
    span: float = 1.0

    @classmethod
    def of(cls, frames: list[PosedFrame]) -> "FrameValues":
        channels = {frame.image.shape[2] for frame in frames}
        if channels == {3}:
            return cls("rgb")
        if channels != {1}:
            raise InputError(None, f"frames must all be RGB (3 channels) or all °C (1), got {sorted(channels)}")
        values = np.concatenate([frame.image[np.isfinite(frame.image)] for frame in frames])
        if not len(values):
            raise InputError(None, "no frame holds a known temperature")
        low, high = float(values.min()), float(values.max())
        return cls("thermal", low, max(high - low, 1e-6))

    def normalised(self, image: np.ndarray) -> np.ndarray:
        return (image - self.low) / self.span


@dataclass(frozen=True)
class Scene:
    """What a flight's frames fix for an optimisation of part of its splats (``tiled_optimise``):
    the cameras' ``extent`` (CRS units: the centres' learning rate, the densification's and
    pruning's sizes), the ``background`` (C,) 0–1 uncovered pixels take (the frames' mean) and,
    for °C frames, the ``colour_span`` (°C) the fitted splats' thermal colours span."""

    extent: float
    background: tuple[float, ...]
    colour_span: tuple[float, float] | None = None


@dataclass(frozen=True)
class Optimised:
    """``splats`` fitted; ``steps`` taken in ``seconds``; ``ended_by`` ``steps`` or ``time``;
    ``history``: one row per densification and at the end (step, loss, splats, seconds)."""

    splats: Splats
    steps: int
    seconds: float
    ended_by: str
    history: list[dict] = field(default_factory=list)

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else float("nan")


def split_frames(frames: list[PosedFrame], holdout_every: int) -> tuple[list[PosedFrame], list[PosedFrame]]:
    """(training, held out): frames sorted by name, every ``holdout_every``-th from the first held out."""
    by_name = {frame.name: frame for frame in frames}
    training, held_out = split_names(list(by_name), holdout_every)
    return [by_name[name] for name in training], [by_name[name] for name in held_out]


def split_names(names: list[str], holdout_every: int) -> tuple[list[str], list[str]]:
    """(training, held out): frame names sorted, every ``holdout_every``-th from the first held out."""
    ordered = sorted(names)
    held_out = [name for index, name in enumerate(ordered) if index % holdout_every == 0]
    training = [name for index, name in enumerate(ordered) if index % holdout_every != 0]
    if not training or not held_out:
        raise InputError(None, f"{len(names)} posed frames: too few to hold every {holdout_every}th out and train on the rest")
    return training, held_out


@torch_threads
def optimise(splats: Splats, frames: list[PosedFrame], params: OptimiseParams = OptimiseParams(),
             values: FrameValues | None = None,
             progress: Callable[[int, int, float], None] | None = None, scene: Scene | None = None) -> Optimised:
    """Fit ``splats`` to the training ``frames`` (see the module); ``values`` how their values map
    to 0–1 (default: from the frames); ``progress(step, steps, loss)`` after each step; ``scene``
    the extent, background and colour span of a whole flight these frames are part of (default:
    these frames')."""
    from pytorch_msssim import ssim

    if not len(splats):
        raise InputError(None, "no splats to optimise")
    if not frames:
        raise InputError(None, "no training frames to optimise against")
    values = values or FrameValues.of(frames)
    targets = [torch.as_tensor(values.normalised(frame.image), dtype=torch.float32) for frame in frames]
    background = mean_colour(targets) if scene is None else torch.tensor(scene.background, dtype=torch.float32)
    generator = torch.Generator().manual_seed(params.seed)
    extent = camera_extent([frame.camera for frame in frames]) if scene is None else scene.extent
    state = _Trainable.of(splats, values, params.sh_degree, params.opacity_floor)
    optimiser = state.optimiser(params, extent)
    until = int(params.densify_until * params.steps)
    gradient_sum, seen = torch.zeros(len(state)), torch.zeros(len(state))
    order = torch.randperm(len(frames), generator=generator)
    started, history, loss_value, step, ended_by = time.perf_counter(), [], float("nan"), 0, "steps"
    while step < params.steps:
        if params.seconds and time.perf_counter() - started > params.seconds:
            ended_by = "time"
            break
        if step and step % len(frames) == 0:
            order = torch.randperm(len(frames), generator=generator)
        index = int(order[step % len(frames)])
        frame, target = frames[index], targets[index]
        _set_position_rate(optimiser, params, extent, step)
        result = render(state.gaussians(), frame.camera, "alpha", background=background, keep_projection=True)
        step += 1
        if not result.image.requires_grad or not torch.isfinite(target).any():
            continue                    # the frame sees no splat, or knows no pixel: nothing to learn from it
        result.projection.means2d.retain_grad()
        loss = _loss(result.image, target, params.ssim_weight, ssim, frame.whole)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        loss_value = float(loss.detach())
        with torch.no_grad():
            grad = result.projection.means2d.grad
            visible = result.projection.radii[:, 0] > 0
            if grad is not None:
                size = frame.camera if frame.whole is None else frame.whole
                scaled = grad * torch.tensor([size.width / 2, size.height / 2])
                gradient_sum += torch.where(visible, scaled.norm(dim=-1), torch.zeros(len(state)))
                seen += visible.to(torch.float32)
        if params.densify_from <= step <= until and step % params.densify_every == 0:
            keep = state.densify(gradient_sum / seen.clamp_min(1), params, extent, generator)
            optimiser = state.reindexed(optimiser, keep, params, extent)
            gradient_sum, seen = torch.zeros(len(state)), torch.zeros(len(state))
            history.append({"step": step, "loss": loss_value, "splats": len(state),
                            "seconds": time.perf_counter() - started})
        if progress:
            progress(step, params.steps, loss_value)
    seconds = time.perf_counter() - started
    history.append({"step": step, "loss": loss_value, "splats": len(state), "seconds": seconds})
    return Optimised(state.splats(splats, values, None if scene is None else scene.colour_span), step, seconds,
                     ended_by, history)


def _loss(image: torch.Tensor, target: torch.Tensor, ssim_weight: float, ssim, whole=None) -> torch.Tensor:
    """(1 − λ) L1 + λ (1 − SSIM) over the target's known values; for a window of a frame
    (``whole``, ``frames.WholeFrame``) each term weighted by the window's share of the frame's."""
    known = torch.isfinite(target)
    filled = torch.where(known, target, image.detach())
    l1 = (image - filled).abs()[known].mean()
    structural = ssim(image.permute(2, 0, 1)[None], filled.permute(2, 0, 1)[None], data_range=1.0)
    if whole is None:
        return (1 - ssim_weight) * l1 + ssim_weight * (1 - structural)
    return (1 - ssim_weight) * l1 * whole.value_share + ssim_weight * (1 - structural) * whole.ssim_share


def mean_colour(targets: list[torch.Tensor]) -> torch.Tensor:
    """(C,) float32: the mean of (H, W, C) ``targets`` over their known (finite) values, summed in float64."""
    stacked = torch.cat([target.reshape(-1, target.shape[-1]).to(torch.float64) for target in targets])
    return torch.nanmean(stacked, dim=0).to(torch.float32)


def camera_extent(cameras: list) -> float:
    """3DGS's scene scale: 1.1 × the largest distance of a camera centre from their mean (CRS units)."""
    centres = np.array([camera.centre for camera in cameras])
    return float(1.1 * max(np.linalg.norm(centres - centres.mean(axis=0), axis=1).max(), 1e-3))


def _set_position_rate(optimiser: torch.optim.Adam, params: OptimiseParams, extent: float, step: int) -> None:
    fraction = step / max(params.steps, 1)
    optimiser.param_groups[0]["lr"] = params.position_lr * extent * 0.01 ** fraction


class _Trainable:
    """The optimised tensors (float32, leaf) and which input splat each one descends from."""

    GROUPS = ("means", "log_scales", "quaternions", "opacity_logits", "dc", "rest")

    def __init__(self, tensors: dict[str, torch.Tensor], source: np.ndarray, antialiased: bool):
        self.tensors, self.source, self.antialiased = tensors, source, antialiased

    @classmethod
    def of(cls, splats: Splats, values: FrameValues, sh_degree: int, opacity_floor: float) -> "_Trainable":
        if values.kind == "thermal":
            if "temperature" not in splats.extras:
                raise InputError(None, "the splats carry no temperature: they cannot be fitted to °C frames")
            dc = ((values.normalised(_known_temperatures(splats, values)) - 0.5) / SH_C0)[:, None]
        else:
            dc = splats.sh_dc.astype(np.float64)
        channels = dc.shape[1]
        rest = np.zeros((len(splats), SH_REST[sh_degree], channels))
        if values.kind == "rgb" and sh_degree and splats.sh_rest.shape[1] >= 3:
            rest = splats.sh_rest[:, :3].astype(np.float64)
        tensor = lambda array: torch.tensor(np.asarray(array, dtype=np.float32), requires_grad=True)  # noqa: E731
        tensors = {"means": tensor(splats.centres), "log_scales": tensor(splats.log_scales),
                   "quaternions": tensor(splats.quaternions), "opacity_logits": tensor(np.maximum(splats.opacity_logits, logit(opacity_floor))),
                   "dc": tensor(dc), "rest": tensor(rest)}
        return cls(tensors, np.arange(len(splats)), splats.antialiased)

    def __len__(self) -> int:
        return len(self.tensors["means"])

    def gaussians(self) -> Gaussians:
        t = self.tensors
        colours = torch.cat([t["dc"][:, None], t["rest"]], dim=1)
        return Gaussians(t["means"], t["log_scales"], t["quaternions"], t["opacity_logits"], colours, self.antialiased)

    def optimiser(self, params: OptimiseParams, extent: float) -> torch.optim.Adam:
        rates = (params.position_lr * extent, params.scale_lr, params.rotation_lr, params.opacity_lr,
                 params.colour_lr, params.colour_lr / 20)
        return torch.optim.Adam([{"params": [self.tensors[name]], "lr": rate, "name": name}
                                 for name, rate in zip(self.GROUPS, rates)], eps=1e-15)

    def densify(self, gradients: torch.Tensor, params: OptimiseParams, extent: float,
                generator: torch.Generator) -> torch.Tensor:
        """Clone, split and prune (see the module); the new tensors replace the old, and the
        returned (M,) index says which old splat each new one copies (−1 … for none)."""
        with torch.no_grad():
            t = self.tensors
            largest = torch.exp(t["log_scales"]).max(dim=1).values
            selected = gradients >= params.grad_threshold
            room = params.max_splats - len(self)
            if selected.sum() > max(room, 0):
                selected = torch.zeros_like(selected)
                if room > 0:
                    selected[torch.topk(gradients, room).indices] = True
            small = largest <= params.dense_fraction * extent
            clone, split = selected & small, selected & ~small
            alive = (torch.sigmoid(t["opacity_logits"]) >= params.prune_opacity) & \
                (largest <= params.prune_scale * extent if params.prune_scale else torch.ones_like(selected))
            keep = torch.nonzero(alive & ~split).squeeze(1)
            cloned = torch.nonzero(clone & alive).squeeze(1)
            halves = torch.nonzero(split).squeeze(1).repeat(2)
            index = torch.cat([keep, cloned, halves])
            new = {name: values[index].clone() for name, values in t.items()}
            if len(halves):
                scales = torch.exp(t["log_scales"][halves])
                offsets = torch.randn(len(halves), 3, generator=generator) * scales
                rotations = quaternion_to_rotation(t["quaternions"][halves])
                start = len(keep) + len(cloned)
                new["means"][start:] += small_matmul(rotations, offsets[:, :, None]).squeeze(-1)
                new["log_scales"][start:] -= np.log(SPLIT_SHRINK)
            self.tensors = {name: values.requires_grad_(True) for name, values in new.items()}
            self.source = self.source[index.numpy()]
            fresh = torch.zeros(len(index), dtype=torch.bool)
            fresh[len(keep):] = True
            return torch.where(fresh, torch.full_like(index, -1), index)

    def reindexed(self, optimiser: torch.optim.Adam, index: torch.Tensor, params: OptimiseParams,
                  extent: float) -> torch.optim.Adam:
        """A new Adam over the new tensors, each splat's moments carried from the one it copies."""
        rebuilt = self.optimiser(params, extent)
        for old_group, group in zip(optimiser.param_groups, rebuilt.param_groups):
            group["lr"] = old_group["lr"]
            old_state = optimiser.state.get(old_group["params"][0], {})
            if not old_state:
                continue
            parameter = group["params"][0]
            carried = {"step": old_state["step"].clone()}
            for moment in ("exp_avg", "exp_avg_sq"):
                values = torch.zeros_like(parameter)
                known = index >= 0
                values[known] = old_state[moment][index[known]]
                carried[moment] = values
            rebuilt.state[parameter] = carried
        return rebuilt

    def splats(self, initial: Splats, values: FrameValues, colour_span: tuple[float, float] | None = None) -> Splats:
        """The fitted splats: extras carried from the splat each descends from; for °C frames, the
        fitted temperature kept per splat and the colour drawn from it (over ``colour_span``, °C,
        default the fitted temperatures' own)."""
        t = {name: tensor.detach().numpy().astype(np.float64) for name, tensor in self.tensors.items()}
        extras = {name: np.asarray(extra)[self.source] for name, extra in initial.extras.items()}
        fitted = replace(initial, centres=t["means"], log_scales=t["log_scales"], quaternions=t["quaternions"],
                         opacity_logits=np.clip(t["opacity_logits"], logit(1e-6), logit(1 - 1e-6)),
                         sh_dc=initial.sh_dc[self.source], sh_rest=np.zeros((len(self), 0, 3)), extras=extras)
        if values.kind == "thermal":
            celsius = values.low + values.span * (0.5 + SH_C0 * t["dc"][:, 0])
            cloud = PointCloud(fitted.centres, fitted.origin, fitted.crs, {"temperature": celsius.astype(np.float32)})
            return recoloured(fitted, cloud, "thermal", colour_span)
        return replace(fitted, sh_dc=t["dc"], sh_rest=t["rest"] if t["rest"].shape[1] else None)


def posed_split(model, images_dir, splats: Splats, params: OptimiseParams, thermal=None, tiff_scale: float | None = None,
                tiff_offset: float = 0.0) -> tuple[list[PosedFrame], list[PosedFrame], FrameValues]:
    """The frames of a COLMAP ``model`` (``frames.ColmapModel``) read from ``images_dir`` (photos,
    or radiometric frames decoded with ``thermal``) at ``params.max_width``, split into
    (training, held out), and how their values map to 0–1."""
    from gaussianfusion_core.splat.frames import image_reader, posed_frames

    _, images = image_reader(images_dir, thermal, tiff_scale, tiff_offset)
    frames = posed_frames(model, images, splats.origin, splats.crs, params.max_width)
    training, held_out = split_frames(frames, params.holdout_every)
    return training, held_out, FrameValues.of(training)


def held_out_scores(initial: Splats, optimised: Splats, frames: list[PosedFrame], values: FrameValues | None = None,
                    training: list[PosedFrame] | None = None, images: dict | None = None) -> list[dict]:
    """One row per held-out frame: PSNR (dB) and SSIM of the method's init-only render
    (``initial``, normalised compositing) and of ``optimised`` (alpha), and the share of the
    frame either covers (see the module). ``values`` and the background come from ``training``.
    ``images``, when given, gets frame name → (target, init, optimised), each (H, W, C) 0–1."""
    reference = training or frames
    values = values or FrameValues.of(reference)
    background = mean_colour([torch.as_tensor(values.normalised(frame.image), dtype=torch.float32)
                               for frame in reference])
    return [frame_scores(initial, optimised, frame, values, background, images) for frame in frames]


def frame_scores(initial: Splats | None, optimised: Splats | None, frame: PosedFrame, values: FrameValues,
                 background: torch.Tensor, images: dict | None = None) -> dict:
    """One held-out ``frame``'s row of ``held_out_scores``: ``initial`` (normalised compositing)
    and ``optimised`` (alpha) rendered through its camera (None: no splat seen, every pixel the
    ``background``) and scored against it."""
    target = torch.as_tensor(values.normalised(frame.image), dtype=torch.float32)
    row = {"frame": frame.name, "width": frame.camera.width, "height": frame.camera.height,
           "known_pixels": float(torch.isfinite(target).all(-1).float().mean())}
    for name, splats, mode in (("init", initial, "normalised"), ("optimised", optimised, "alpha")):
        if splats is None:
            image = background.expand(frame.camera.height, frame.camera.width, len(background))
            coverage = torch.zeros(frame.camera.height, frame.camera.width)
        else:
            with torch.no_grad():
                result = render(_score_gaussians(splats, values), frame.camera, mode, background=background)
            image = torch.where(torch.isfinite(result.image), result.image, background)
            coverage = result.coverage
        row.update({f"{name}_psnr_db": psnr(image, target), f"{name}_ssim": ssim_score(image, target),
                    f"{name}_coverage": float((coverage > 0.5).float().mean())})
        if images is not None:
            images.setdefault(frame.name, [target.numpy()]).append(image.clamp(0, 1).numpy())
    return row


def _score_gaussians(splats: Splats, values: FrameValues) -> Gaussians:
    from gaussianfusion_core.splat.rasterise import gaussians_from_splats

    if values.kind == "thermal":
        return gaussians_from_splats(splats, colours=values.normalised(_known_temperatures(splats, values))[:, None])
    return gaussians_from_splats(splats)


def _known_temperatures(splats: Splats, values: FrameValues) -> np.ndarray:
    """(N,) the splats' °C, an unknown one taking the splats' mean (the frames' low end if none is known)."""
    celsius = np.asarray(splats.extras["temperature"], dtype=np.float64)
    known = np.isfinite(celsius)
    return np.where(known, celsius, celsius[known].mean() if known.any() else values.low)


def psnr(image: torch.Tensor, target: torch.Tensor) -> float:
    """10 log₁₀(1 / MSE) over the target's known pixels, dB (values 0–1)."""
    known = torch.isfinite(target)
    mse = float(((image - torch.where(known, target, image)) ** 2)[known].mean())
    return float(10 * np.log10(1.0 / mse)) if mse > 0 else float("inf")


def ssim_score(image: torch.Tensor, target: torch.Tensor) -> float:
    """SSIM (pytorch-msssim's, data range 1) of (H, W, C) ``image`` against ``target`` 0–1, the
    target's unknown values taken from the image."""
    from pytorch_msssim import ssim

    filled = torch.where(torch.isfinite(target), target, image)
    return float(ssim(image.permute(2, 0, 1)[None].clamp(0, 1), filled.permute(2, 0, 1)[None].clamp(0, 1), data_range=1.0))
