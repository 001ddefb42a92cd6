"""The ``sam6d`` pose backend: the official SAM-6D pose estimation model in the pipeline.

Per object, once (at onboarding, cached with the templates): 42 template crops -> ViT features
at 5000 points per view -> farthest point sampling to 2048 points (``templates.extras["pem"]``).
Per frame: every detection of the object -> observed points and crop -> the network, in chunks
of ``chunk_size`` instances so memory stays bounded whatever their number.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ...errors import InputError
from ...precision import autocast, check_precision, torch_dtype
from ...stages import PoseEstimator, StageContext, register_pose_estimator
from ...types import Detections, ObjectTemplates, Observation, PoseEstimates

if TYPE_CHECKING:
    from .model import PoseEstimationModel

EXTRA_KEY = "pem"
_MAX_PREPARED = 8  # objects whose network-side template tensors stay in memory


@dataclass(frozen=True)
class PemEstimatorConfig:
    checkpoint: str | None = None  # path; None = sam-6d-pem-base.pth in the weights directory
    weights_dir: str | None = None
    precision: str = "float32"  # network autocast dtype: float32 | bfloat16 | float16 (GPU)
    chunk_size: int = 8  # instances per forward pass
    n_template_points: int = 5000  # per view, before FPS
    n_object_points: int = 2048  # template points after FPS
    n_observed_points: int = 2048
    n_model_points: int = 1024  # CAD surface samples for the hypothesis and pose scores
    outlier_factor: float = 0.6  # observed points farther than this x diameter from their mean are dropped
    min_pixels: int = 32
    min_points: int = 4
    seed: int = 1


class PemPoseEstimator(PoseEstimator):
    """Pose stage of the presets that use the official PEM. Call with (observation, detections, {id: templates}).

    ``model`` may be given directly (e.g. built from another configuration; with a precision
    other than float32 its Linear/Conv weights are cast in place); otherwise the checkpoint is
    loaded on construction, so a missing file fails before any work is done.
    """

    name = "sam6d"

    def __init__(
        self,
        config: PemEstimatorConfig = PemEstimatorConfig(),
        device: str | torch.device = "cpu",
        model: PoseEstimationModel | None = None,
    ):
        check_precision(config.precision, "precision")
        if config.chunk_size < 1:
            raise InputError(f"chunk_size must be >= 1, got {config.chunk_size}")
        self.config = config
        self.device = torch.device(device)
        if model is None:
            from ...weights import file_key, resolve_weights
            from .checkpoint import load_pem_checkpoint

            path = resolve_weights("sam6d-pem", config.checkpoint or None, config.weights_dir)
            model = load_pem_checkpoint(path)
            self._model_key = file_key(path)
        else:
            from ...state_dict import state_hash

            self._model_key = "module:" + state_hash(model)
        self.model = model.to(self.device).eval()
        dtype = torch_dtype(config.precision, self.device.type)  # "auto" resolved for this device
        if dtype != torch.float32:
            cast_matmul_weights(self.model, dtype)
        self._prepared: OrderedDict[str, tuple] = OrderedDict()

    @property
    def cache_key(self) -> str:
        """Onboarding cache key part: the template features depend on the weights and the sampling."""
        c = self.config
        return f"{self.name}:{self._model_key}:{c.precision}:{c.n_template_points}:{c.n_object_points}:{c.seed}"

    def _autocast(self):
        return autocast(self.device.type, self.config.precision)

    # --- per object -------------------------------------------------------------------------
    def prepare(self, templates: ObjectTemplates) -> None:
        """Template features of one object, stored in ``templates.extras["pem"]`` (cached on disk):
        dense_po (2048, 3) m, dense_fo (2048, C) and key, their memo key (see :func:`_object_key`)."""
        from .preprocess import prepare_templates

        gen = torch.Generator().manual_seed(self.config.seed)
        rgb, pts, choose = prepare_templates(templates, generator=gen, n_points=self.config.n_template_points)
        with torch.inference_mode(), self._autocast():
            dense_po, dense_fo = self.model.feature_extraction.object_features(
                rgb.to(self.device), pts.to(self.device), choose.to(self.device), npoint=self.config.n_object_points
            )
        ex: dict[str, Any] = {
            "dense_po": dense_po[0].float().cpu().numpy(),
            "dense_fo": dense_fo[0].float().cpu().numpy(),
        }
        ex["key"] = _object_key(templates, ex)
        templates.extras[EXTRA_KEY] = ex

    def _object(self, templates: ObjectTemplates):
        """Object-side network work and CAD samples, memoised by the object and its template features."""
        if EXTRA_KEY not in templates.extras:
            self.prepare(templates)
        ex = templates.extras[EXTRA_KEY]
        key = str(ex["key"]) if "key" in ex else _object_key(templates, ex)
        if key in self._prepared:
            self._prepared.move_to_end(key)
        else:
            po = torch.from_numpy(np.asarray(ex["dense_po"], np.float32))[None].to(self.device)
            fo = torch.from_numpy(np.asarray(ex["dense_fo"], np.float32))[None].to(self.device)
            with torch.inference_mode(), self._autocast():
                prepared = self.model.prepare_object(po, fo)
            model_pts = _model_points(templates, self.config.n_model_points, self.config.seed)
            self._prepared[key] = (prepared, torch.from_numpy(model_pts)[None].to(self.device))
            while len(self._prepared) > _MAX_PREPARED:  # ~45 MB each (the template geometric embedding)
                self._prepared.popitem(last=False)
        return self._prepared[key]

    # --- per frame --------------------------------------------------------------------------
    def __call__(
        self, obs: Observation, detections: Detections, templates: dict[int, ObjectTemplates]
    ) -> PoseEstimates:
        rows: list[tuple[int, np.ndarray, np.ndarray, float]] = []
        for oid in np.unique(detections.object_ids):
            idx = np.nonzero(detections.object_ids == oid)[0]
            rows += self.estimate_object(obs, [detections.masks[i] for i in idx], templates[int(oid)], idx)
        return PoseEstimates.from_rows(rows, detections)

    def estimate_object(
        self, obs: Observation, masks: list[np.ndarray], templates: ObjectTemplates, index: np.ndarray | None = None
    ) -> list[tuple[int, np.ndarray, np.ndarray, float]]:
        """(index, R (3,3), t (3,) m, pose score) for each mask that has enough valid depth."""
        from .preprocess import prepare_instance, stack_instances

        cfg = self.config
        index = np.arange(len(masks)) if index is None else index
        prepared, model_pts = self._object(templates)
        gen = torch.Generator().manual_seed(cfg.seed)
        items = []
        for i, mask in zip(index, masks):
            inst = prepare_instance(
                obs,
                mask,
                templates.object.diameter,
                generator=gen,
                n_points=cfg.n_observed_points,
                outlier_factor=cfg.outlier_factor,
                min_pixels=cfg.min_pixels,
                min_points=cfg.min_points,
            )
            if inst is not None:
                items.append((int(i), inst))
        if not items:
            return []
        batch = stack_instances([it[1] for it in items])
        sample_gen = torch.Generator().manual_seed(cfg.seed)  # CPU draws: same poses on any device
        with self._autocast():
            R, t, score = run_chunked(self.model, batch, model_pts, prepared, cfg.chunk_size, sample_gen)
        return [(i, R[k], t[k], float(score[k])) for k, (i, _) in enumerate(items)]


def cast_matmul_weights(model: torch.nn.Module, dtype: torch.dtype) -> torch.nn.Module:
    """Store Linear/Conv weights in ``dtype`` (in place) for running under autocast to ``dtype``.

    Autocast would cast them on every call anyway (the same rounding); casting once saves that
    copy, which costs ~20 % of a bf16 ViT forward on the CPU. Norm layers, embeddings, tokens and
    buffers (e.g. the sinusoid frequencies) stay float32, as autocast keeps them.
    """
    for m in model.modules():
        if isinstance(m, (torch.nn.Linear, torch.nn.Conv1d, torch.nn.Conv2d)):
            m.to(dtype)
    return model


@torch.inference_mode()
def run_chunked(
    model: PoseEstimationModel,
    batch: dict[str, torch.Tensor],
    model_pts: torch.Tensor,
    prepared,
    chunk_size: int,
    generator: torch.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The network on ``chunk_size`` instances at a time: R (B,3,3), t (B,3) m, pose score (B,) as numpy.

    ``batch`` holds pts (B,N,3) m, rgb (B,3,224,224), rgb_choose (B,N) on any device; each chunk is
    moved to the model's device, so only one chunk's activations exist at a time.
    """
    device = next(model.parameters()).device
    n = batch["pts"].shape[0]
    # drawn up front, one row per instance, so results do not depend on the chunk size
    uniforms = torch.rand(
        n,
        3 * model.config.n_proposal1,
        generator=generator,
        device=generator.device if generator is not None else device,
    )
    Rs, ts, ss = [], [], []
    for start in range(0, n, chunk_size):
        sl = {k: v[start : start + chunk_size].to(device) for k, v in batch.items()}
        res = model.estimate(
            sl["pts"],
            sl["rgb"],
            sl["rgb_choose"],
            model_pts,
            prepared,
            uniforms=uniforms[start : start + chunk_size].to(device),
        )
        Rs.append(res["pred_R"].float().cpu())
        ts.append(res["pred_t"].float().cpu())
        ss.append(res["pred_pose_score"].float().cpu())
    return torch.cat(Rs).numpy(), torch.cat(ts).numpy(), torch.cat(ss).numpy()


def _object_key(templates: ObjectTemplates, ex: dict) -> str:
    """Memo key of an object's network-side tensors: sha1 of the mesh and its template features."""
    import hashlib

    h = hashlib.sha1(templates.object.content_hash().encode())
    for name in ("dense_po", "dense_fo"):
        h.update(np.ascontiguousarray(ex[name], np.float32).tobytes())
    return h.hexdigest()


def _model_points(templates: ObjectTemplates, n: int, seed: int) -> np.ndarray:
    """(n, 3) float32 surface samples of the object (m, object frame), reproducible from ``seed``."""
    from ...geometry.mesh_ops import sample_surface

    obj = templates.object
    pts, _ = sample_surface(obj.vertices, obj.faces, n, seed=seed)
    return np.ascontiguousarray(pts, np.float32)


@register_pose_estimator(
    "sam6d",
    config=PemEstimatorConfig,
    requires="sam6d[pem] + sam-6d-pem-base.pth",
    summary="the official SAM-6D Pose Estimation Model (released checkpoint)",
)
def _build(context: StageContext, variant: str | None, config: PemEstimatorConfig) -> PemPoseEstimator:
    return PemPoseEstimator(
        replace(config, weights_dir=context.weights_dir, precision=context.precision), device=context.device
    )
