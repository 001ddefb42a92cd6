"""Data passed between stages.

Conventions, stated once for the whole package:

* Units are **metres** everywhere inside sam6d. Millimetres exist only at the BOP/SAM-6D file
  boundary (`sam6d.io`), where they are converted once.
* Poses map object to camera: ``p_cam = R @ p_obj + t``.
* Camera frame is OpenCV (x right, y down, z forward); pixel (u=col, v=row) has its centre at
  integer coordinates, so ``X = (u - cx) Z / fx``.
* Images are RGB ``uint8`` (H, W, 3); depth is ``float32`` (H, W) metres with 0 = missing.
* Boxes are ``xyxy`` floats with an exclusive max: ``w = x2 - x1`` is the pixel count.
* Arrays in these dataclasses are numpy; stages convert to torch internally.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import InputError, MeshError

if TYPE_CHECKING:
    import torch

__all__ = [
    "ObjectModel",
    "Observation",
    "ObjectTemplates",
    "Descriptors",
    "Proposals",
    "Detections",
    "PoseEstimates",
]


def _as_f32(a, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32)
    if a.ndim != len(shape_tail) + 1 or a.shape[1:] != shape_tail:
        raise InputError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), got {a.shape}")
    return a


@dataclass
class ObjectModel:
    """A rigid object's mesh in metres, with derived quantities.

    vertices (V, 3) float32 m, faces (F, 3) int64, optional vertex_colors (V, 3) uint8,
    optional uv (V, 2) float32 + texture (h, w, 3) uint8. ``points``/``point_normals`` are
    (N, 3) surface samples drawn with a fixed seed; ``diameter`` is the largest vertex distance (m).
    """

    vertices: np.ndarray
    faces: np.ndarray
    object_id: int = 1
    label: str = "object"
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    n_points: int = 2048
    seed: int = 0
    points: np.ndarray = field(init=False, repr=False)
    point_normals: np.ndarray = field(init=False, repr=False)
    diameter: float = field(init=False)
    _content_hash: str | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or len(self.vertices) == 0:
            raise MeshError(
                f"mesh '{self.label}' has no vertices (shape {self.vertices.shape}); "
                "check that the file is a triangle mesh"
            )
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise MeshError(f"mesh '{self.label}' has no triangle faces; sam6d needs a surface mesh, not a point cloud")
        if self.faces.min() < 0 or self.faces.max() >= len(self.vertices):
            raise MeshError(f"mesh '{self.label}' has face indices outside its {len(self.vertices)} vertices")
        if not np.isfinite(self.vertices).all():
            raise MeshError(f"mesh '{self.label}' has NaN or infinite vertex coordinates")
        if self.vertex_colors is not None:
            self.vertex_colors = np.ascontiguousarray(self.vertex_colors[:, :3], dtype=np.uint8)
        if (self.uv is None) != (self.texture is None):
            raise MeshError(f"mesh '{self.label}': uv and texture must be given together")
        if self.uv is not None:
            assert self.texture is not None  # checked just above: given together
            self.uv = np.ascontiguousarray(self.uv, dtype=np.float32)
            self.texture = np.ascontiguousarray(self.texture[..., :3], dtype=np.uint8)
        from .geometry.mesh_ops import mesh_diameter, sample_surface

        self.diameter = mesh_diameter(self.vertices)
        if self.diameter <= 0:
            raise MeshError(f"mesh '{self.label}' is degenerate (all vertices coincide)")
        self.points, self.point_normals = sample_surface(self.vertices, self.faces, self.n_points, self.seed)

    @classmethod
    def from_mesh(
        cls, path: str | Path, units: str = "mm", object_id: int = 1, label: str | None = None, **kwargs
    ) -> ObjectModel:
        """Load .ply/.obj/.stl/.glb (via trimesh). ``units`` is the file's unit: "mm" or "m"."""
        from .checks import check_mesh_units
        from .io.mesh import load_mesh

        model = load_mesh(path, units=units, object_id=object_id, label=label, **kwargs)
        check_mesh_units(model, warn=True)  # a 0.2 mm object is a mesh in metres read as mm
        return model

    @property
    def radius(self) -> float:
        """Largest distance of a vertex from the model origin (m)."""
        return float(np.linalg.norm(self.vertices, axis=1).max())

    @property
    def center(self) -> np.ndarray:
        """Centre of the axis-aligned bounding box (3,) m."""
        return (self.vertices.min(0) + self.vertices.max(0)) / 2

    def content_hash(self) -> str:
        """Stable hash of geometry and appearance (16 hex chars), the onboarding and renderer cache key.

        Computed once, on the first call, and memoised on the object: treat the arrays as read-only
        after construction (build a new ObjectModel for a changed mesh).
        """
        if self._content_hash is None:
            h = hashlib.sha256()
            for a in (self.vertices, self.faces, self.vertex_colors, self.uv, self.texture):
                h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
            self._content_hash = h.hexdigest()[:16]
        return self._content_hash


@dataclass
class Observation:
    """One RGB-D frame: rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = missing), K (3, 3)."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    scene_id: int = 0
    image_id: int = 0

    def __post_init__(self) -> None:
        from .checks import validate_observation

        self.rgb, self.depth, self.K = validate_observation(self.rgb, self.depth, self.K)

    @classmethod
    def from_files(
        cls,
        rgb: str | Path,
        depth: str | Path,
        camera: str | Path | None = None,
        K: np.ndarray | None = None,
        depth_scale: float | None = None,
        scene_id: int = 0,
        image_id: int = 0,
    ) -> Observation:
        """Read rgb (png/jpg), depth (16-bit png in BOP units, or .npy/.exr metres) and a camera file."""
        from .io.observation import load_observation

        return load_observation(
            rgb, depth, camera=camera, K=K, depth_scale=depth_scale, scene_id=scene_id, image_id=image_id
        )

    @property
    def height(self) -> int:
        return self.rgb.shape[0]

    @property
    def width(self) -> int:
        return self.rgb.shape[1]


@dataclass
class Descriptors:
    """What a descriptor backend returns for N masked crops (same interface as DINOv2).

    global_ (N, D) L2-normalised; patches (N, P, C) L2-normalised rows, zero rows where invalid;
    patch_valid (N, P) bool. Tensors are torch on the descriptor's device.
    """

    global_: torch.Tensor
    patches: torch.Tensor
    patch_valid: torch.Tensor

    def __len__(self) -> int:
        return int(self.global_.shape[0])

    def to(self, device) -> Descriptors:
        return Descriptors(self.global_.to(device), self.patches.to(device), self.patch_valid.to(device))


@dataclass
class ObjectTemplates:
    """Onboarded object: rendered template views and their descriptors.

    rotations (V, 3, 3) object->camera rotation of each view; translations (V, 3) m; K (3, 3) of the
    template camera; rgb (V, h, w, 3) uint8; mask (V, h, w) bool; xyz (V, h, w, 3) float32 object
    coordinates in m (0 outside the mask); depth (V, h, w) float32 m; boxes (V, 4) xyxy.
    """

    object: ObjectModel
    rotations: np.ndarray
    translations: np.ndarray
    K: np.ndarray
    rgb: np.ndarray
    mask: np.ndarray
    xyz: np.ndarray
    depth: np.ndarray
    boxes: np.ndarray
    descriptors: Descriptors | None = None
    descriptor_name: str = ""
    extras: dict = field(default_factory=dict)

    @property
    def n_views(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def object_id(self) -> int:
        return self.object.object_id


@dataclass
class Proposals:
    """Class-agnostic object proposals: masks (N, H, W) bool, boxes (N, 4) xyxy, scores (N,) in [0, 1]."""

    masks: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.masks.shape[0])

    @classmethod
    def empty(cls, height: int, width: int) -> Proposals:
        return cls(np.zeros((0, height, width), bool), np.zeros((0, 4), np.float32), np.zeros(0, np.float32))

    def select(self, idx) -> Proposals:
        idx = np.asarray(idx, dtype=np.int64)
        return Proposals(self.masks[idx], self.boxes[idx], self.scores[idx])


@dataclass
class Detections:
    """Proposals matched to objects, with the parts of the ISM score.

    object_ids (N,) int; masks (N, H, W) bool; boxes (N, 4) xyxy; scores (N,) final ISM score;
    semantic / appearance / geometric / visible_ratio (N,); best_template (N,) view index;
    proposal_index (N,) index into the segmenter's proposals.
    """

    object_ids: np.ndarray
    masks: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    semantic: np.ndarray
    appearance: np.ndarray
    geometric: np.ndarray
    visible_ratio: np.ndarray
    best_template: np.ndarray
    proposal_index: np.ndarray

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @classmethod
    def empty(cls, height: int, width: int) -> Detections:
        z = np.zeros(0, np.float32)
        zi = np.zeros(0, np.int64)
        return cls(zi, np.zeros((0, height, width), bool), np.zeros((0, 4), np.float32), z, z, z, z, z, zi, zi)

    @classmethod
    def from_poses(cls, poses: PoseEstimates) -> Detections:
        """Detections of posed instances: their masks and boxes, score = pose score, no ISM parts."""
        from .geometry.boxes import mask_boxes

        n = len(poses)
        zeros = np.zeros(n, np.float32)
        return cls(
            object_ids=poses.object_ids.copy(),
            masks=poses.masks,
            boxes=mask_boxes(poses.masks) if n else np.zeros((0, 4)),
            scores=poses.scores.copy(),
            semantic=zeros,
            appearance=zeros.copy(),
            geometric=zeros.copy(),
            visible_ratio=zeros.copy(),
            best_template=np.full(n, -1, np.int64),
            proposal_index=np.full(n, -1, np.int64),
        )

    def select(self, idx) -> Detections:
        idx = np.asarray(idx, dtype=np.int64)
        return Detections(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


@dataclass
class GroundTruth:
    """One annotated object instance, as BOP's scene_gt + scene_gt_info hold it: object id, pose
    object -> camera (R (3, 3), t (3,) metres), ``gt_index`` = position in scene_gt, visibility when
    known; ``mask`` / ``mask_visib`` (H, W) bool (amodal and visible) where the data was made here."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    gt_index: int = 0
    visib_fract: float | None = None
    px_count_visib: int | None = None
    bbox_visib: list[int] | None = None
    mask: np.ndarray | None = None
    mask_visib: np.ndarray | None = None

    @classmethod
    def from_masks(
        cls, obj_id: int, R: np.ndarray, t: np.ndarray, mask: np.ndarray, mask_visib: np.ndarray, gt_index: int = 0
    ) -> GroundTruth:
        """An instance with its masks; the visibility statistics are computed from them (BOP's way)."""
        from .geometry.boxes import mask_bbox_xywh

        n_all, n_vis = int(mask.sum()), int(mask_visib.sum())
        return cls(
            int(obj_id),
            R,
            t,
            gt_index,
            n_vis / n_all if n_all else 0.0,
            n_vis,
            mask_bbox_xywh(mask_visib),
            mask,
            mask_visib,
        )


@dataclass
class PoseEstimates:
    """6D poses: object_ids (N,), R (N, 3, 3), t (N, 3) metres, scores (N,) in [0, 1] (pose score x
    detection score), pose_scores (N,) the estimator's own score, detection_index (N,) into the
    Detections they came from (-1 if none), masks (N, H, W) bool of those detections."""

    object_ids: np.ndarray
    R: np.ndarray
    t: np.ndarray
    scores: np.ndarray
    pose_scores: np.ndarray
    detection_index: np.ndarray
    masks: np.ndarray

    @classmethod
    def from_rows(cls, rows: list[tuple], detections: Detections) -> PoseEstimates:
        """From (detection index, R (3,3), t (3,) m, pose score) rows of a pose stage, in index order.

        ``scores`` = pose score x the detection's score; empty rows give an empty result.
        """
        H, W = detections.masks.shape[1:]
        if not rows:
            return cls.empty(H, W)
        rows = sorted(rows, key=lambda r: r[0])
        idx = np.array([r[0] for r in rows], np.int64)
        pose_scores = np.array([r[3] for r in rows], np.float32)
        return cls(
            object_ids=detections.object_ids[idx].astype(np.int64),
            R=np.stack([r[1] for r in rows]).astype(np.float32),
            t=np.stack([r[2] for r in rows]).astype(np.float32),
            scores=(pose_scores * detections.scores[idx]).astype(np.float32),
            pose_scores=pose_scores,
            detection_index=idx,
            masks=detections.masks[idx],
        )

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @classmethod
    def empty(cls, height: int, width: int) -> PoseEstimates:
        return cls(
            np.zeros(0, np.int64),
            np.zeros((0, 3, 3), np.float32),
            np.zeros((0, 3), np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, np.int64),
            np.zeros((0, height, width), bool),
        )

    def select(self, idx) -> PoseEstimates:
        idx = np.asarray(idx, dtype=np.int64)
        return PoseEstimates(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))
