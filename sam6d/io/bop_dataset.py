"""Reader for datasets in the BOP scene-wise layout. Millimetres are converted to metres here, once.

Layout::

    <root>/models/models_info.json            diameter (mm), symmetries_discrete / _continuous (mm)
    <root>/models/obj_<id:06d>.ply            mesh in mm ("models_eval/" preferred for evaluation)
    <root>/test_targets_bop19.json            [{scene_id, im_id, obj_id, inst_count}, ...]
    <root>/<split>[_<split_type>]/<scene:06d>/scene_camera.json   cam_K, depth_scale (mm per unit)
                                              scene_gt.json        cam_R_m2c, cam_t_m2c (mm), obj_id
                                              scene_gt_info.json   visib_fract, px_count_visib, bbox_visib
                                              rgb/ or gray/, depth/, mask_visib/<im:06d>_<gt:06d>.png
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..types import GroundTruth, ObjectModel, Observation
from .camera import camera_entry

__all__ = ["BopImage", "BopModelInfo", "BopTarget", "BopDataset", "TARGETS_FILE"]

TARGETS_FILE = "test_targets_bop19.json"
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
_DEPTH_EXTS = (".png", ".tif", ".tiff")


def _load_json(path: Path, what: str):
    if not path.is_file():
        raise InputError(
            f"{what} not found: '{path}'; a BOP dataset needs this file (see the BOP format, "
            "https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)"
        )
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"cannot parse {what} '{path}' as JSON ({e}); fix or regenerate the file") from e


def _find_file(folder: Path, stem: str, exts: tuple[str, ...]) -> Path | None:
    for ext in exts:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header (PIL reads no pixels)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except Exception as e:  # noqa: BLE001 - any decoder failure is a bad input file
        raise InputError(f"cannot read image '{path}' ({e}); it is not a readable image") from e


# BOP19: ground truth less than 10 % visible is not a target and is not counted in recall.
VISIB_MIN = 0.1


@dataclass
class BopImage:
    """One image of a scene: K (3,3), depth_scale (mm per depth unit), file paths, ground truth."""

    scene_id: int
    im_id: int
    K: np.ndarray
    depth_scale: float
    width: int
    height: int
    rgb_path: Path | None
    depth_path: Path | None
    gt: list[GroundTruth] = field(default_factory=list)
    mask_dir: Path | None = None

    def depth(self) -> np.ndarray:
        """(H, W) float32 metres, 0 = missing (depth_mm = value * depth_scale)."""
        from .images import read_depth

        if self.depth_path is None:
            raise InputError(
                f"scene {self.scene_id} image {self.im_id} has no depth file; BOP expects "
                f"depth/{self.im_id:06d}.png next to scene_camera.json"
            )
        return read_depth(self.depth_path, depth_scale=self.depth_scale)

    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB (grey images repeated to 3 channels)."""
        from .images import read_rgb

        if self.rgb_path is None:
            raise InputError(
                f"scene {self.scene_id} image {self.im_id} has no colour image; BOP expects "
                f"rgb/{self.im_id:06d}.png (or .jpg/.tif, or gray/)"
            )
        return read_rgb(self.rgb_path)

    def observation(self) -> Observation:
        """rgb + depth in metres + K, with scene_id / image_id set."""
        return Observation(
            rgb=self.rgb(), depth=self.depth(), K=self.K.copy(), scene_id=self.scene_id, image_id=self.im_id
        )

    def mask_visib(self, gt_index: int) -> np.ndarray | None:
        """(H, W) bool visible mask of gt ``gt_index`` from mask_visib/, None if the file is absent."""
        if self.mask_dir is None:
            return None
        p = _find_file(self.mask_dir, f"{self.im_id:06d}_{int(gt_index):06d}", (".png", ".tif"))
        if p is None:
            return None
        from .images import decode_image

        m = decode_image(p, "mask")
        if m.ndim == 3:
            m = m[:, :, 0]
        return m > 0


@dataclass
class BopModelInfo:
    """models_info.json entry in metres: diameter (m), mesh paths, symmetries (translations in metres)."""

    obj_id: int
    diameter: float
    path: Path
    eval_path: Path | None = None
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)  # each (4, 4)
    symmetries_continuous: list[dict] = field(default_factory=list)  # {"axis": (3,), "offset": (3,) m}


@dataclass(frozen=True)
class BopTarget:
    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def _parse_info(obj_id: int, d: dict, models_dir: Path, eval_dir: Path | None, where: str) -> BopModelInfo:
    if "diameter" not in d:
        raise InputError(
            f"object {obj_id} in {where} has no 'diameter' (mm); BOP models_info.json needs it for every object"
        )
    disc = []
    for k, s in enumerate(d.get("symmetries_discrete", []) or []):
        T = np.asarray(s, np.float64)
        if T.size != 16:
            raise InputError(
                f"object {obj_id} in {where}: symmetries_discrete[{k}] has {T.size} values; "
                "each must be 16 numbers (4x4 row-major, translation in mm)"
            )
        T = T.reshape(4, 4).copy()
        T[:3, 3] /= 1000.0
        disc.append(T)
    cont = []
    for k, s in enumerate(d.get("symmetries_continuous", []) or []):
        if not isinstance(s, dict) or "axis" not in s:
            raise InputError(
                f"object {obj_id} in {where}: symmetries_continuous[{k}] must be "
                '{"axis": [x, y, z], "offset": [x, y, z] (mm)}'
            )
        axis = np.asarray(s["axis"], np.float64).reshape(3)
        offset = np.asarray(s.get("offset", [0, 0, 0]), np.float64).reshape(3) / 1000.0
        cont.append({"axis": axis, "offset": offset})
    name = f"obj_{obj_id:06d}.ply"
    ev = eval_dir / name if eval_dir is not None and (eval_dir / name).is_file() else None
    return BopModelInfo(
        obj_id=obj_id,
        diameter=float(d["diameter"]) / 1000.0,
        path=models_dir / name,
        eval_path=ev,
        symmetries_discrete=disc,
        symmetries_continuous=cont,
    )


class BopDataset:
    """A BOP dataset split: ``BopDataset("/data/lmo", "test")`` reads ``/data/lmo/test/<scene>/...``."""

    def __init__(self, root: str | Path, split: str = "test", split_type: str | None = None) -> None:
        self.root = Path(root).expanduser().resolve()
        if not self.root.is_dir():
            raise InputError(
                f"dataset folder not found: '{self.root}'; give the BOP dataset root "
                "(the folder holding models/ and the split folders, e.g. .../lmo)"
            )
        self.name = self.root.name
        self.split = split
        self.split_type = split_type
        self.split_dir = self.root / (f"{split}_{split_type}" if split_type else split)
        if not self.split_dir.is_dir():
            have = sorted(p.name for p in self.root.iterdir() if p.is_dir() and p.name != "models")
            raise InputError(
                f"split folder not found: '{self.split_dir}'; BOP expects "
                f"<root>/<split>[_<split_type>]/<scene:06d>/ (folders here: {have})"
            )
        models_dir = self.root / "models"
        info_path = models_dir / "models_info.json"
        raw = _load_json(info_path, "models_info.json")
        eval_path = self.root / "models_eval"
        eval_dir = eval_path if eval_path.is_dir() else None
        try:
            self.models: dict[int, BopModelInfo] = {
                int(k): _parse_info(int(k), v, models_dir, eval_dir, str(info_path)) for k, v in raw.items()
            }
        except (AttributeError, TypeError, ValueError) as e:
            if isinstance(e, InputError):
                raise
            raise InputError(f"'{info_path}' must map object ids to {{\"diameter\": mm, ...}} ({e})") from e
        self._scenes: dict[int, tuple[dict, dict, dict | None]] = {}
        self._models_cache: dict[tuple[int, str], ObjectModel] = {}
        self._targets: list[BopTarget] | None = None

    def __repr__(self) -> str:
        return f"BopDataset('{self.root}', split='{self.split_dir.name}', objects={sorted(self.models)})"

    # ------------------------------------------------------------------ scenes and images
    def scene_ids(self) -> list[int]:
        """Sorted ids of the scene folders (6-digit names) of the split."""
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())

    def scene_dir(self, scene_id: int) -> Path:
        d = self.split_dir / f"{int(scene_id):06d}"
        if not d.is_dir():
            raise InputError(
                f"scene folder not found: '{d}'; BOP expects <split>/<scene_id:06d>/ "
                f"(scenes present: {self.scene_ids()})"
            )
        return d

    def _scene(self, scene_id: int) -> tuple[dict, dict, dict | None]:
        if scene_id not in self._scenes:
            d = self.scene_dir(scene_id)
            cams = _load_json(d / "scene_camera.json", "scene_camera.json")
            gt_path = d / "scene_gt.json"
            gts = _load_json(gt_path, "scene_gt.json") if gt_path.is_file() else {}
            info_path = d / "scene_gt_info.json"
            infos = _load_json(info_path, "scene_gt_info.json") if info_path.is_file() else None
            self._scenes[scene_id] = (cams, gts, infos)
        return self._scenes[scene_id]

    def image_ids(self, scene_id: int) -> list[int]:
        """Sorted image ids listed in the scene's scene_camera.json."""
        return sorted(int(k) for k in self._scene(int(scene_id))[0])

    def image(self, scene_id: int, im_id: int) -> BopImage:
        """Camera, file paths and ground truth of one image (pixels are read on demand)."""
        scene_id, im_id = int(scene_id), int(im_id)
        cams, gts, infos = self._scene(scene_id)
        d = self.scene_dir(scene_id)
        key = str(im_id)
        if key not in cams:
            raise InputError(
                f"image {im_id} is not in '{d / 'scene_camera.json'}'; BOP expects an entry "
                f'"{im_id}": {{"cam_K": [...], "depth_scale": ...}}'
            )
        K, depth_scale = camera_entry(cams[key], f"image {im_id} of '{d / 'scene_camera.json'}'")
        stem = f"{im_id:06d}"
        rgb_path = _find_file(d / "rgb", stem, _IMAGE_EXTS) or _find_file(d / "gray", stem, _IMAGE_EXTS)
        depth_path = _find_file(d / "depth", stem, _DEPTH_EXTS)
        if rgb_path is None and depth_path is None:
            raise InputError(
                f"scene {scene_id} image {im_id} has neither rgb/{stem}.png (or gray/, .jpg, "
                f".tif) nor depth/{stem}.png under '{d}'"
            )
        image_path = rgb_path or depth_path
        assert image_path is not None  # one of them exists (checked just above)
        width, height = _image_size(image_path)
        gt_list = gts.get(key, [])
        info_list = infos.get(key) if infos is not None else None
        if info_list is not None and len(info_list) != len(gt_list):
            raise InputError(
                f"scene {scene_id} image {im_id}: scene_gt.json has {len(gt_list)} instances "
                f"but scene_gt_info.json {len(info_list)}; regenerate scene_gt_info.json"
            )
        gt = []
        for k, g in enumerate(gt_list):
            try:
                R = np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3)
                t = np.asarray(g["cam_t_m2c"], np.float64).reshape(3) / 1000.0
                obj_id = int(g["obj_id"])
            except (KeyError, ValueError) as e:
                raise InputError(
                    f"scene {scene_id} image {im_id} gt {k} in scene_gt.json is malformed ({e}); "
                    "expected {obj_id, cam_R_m2c (9), cam_t_m2c (3, mm)}"
                ) from e
            inf = info_list[k] if info_list is not None else {}
            gt.append(
                GroundTruth(
                    obj_id=obj_id,
                    R=R,
                    t=t,
                    gt_index=k,
                    visib_fract=float(inf["visib_fract"]) if "visib_fract" in inf else None,
                    px_count_visib=int(inf["px_count_visib"]) if "px_count_visib" in inf else None,
                    bbox_visib=[int(v) for v in inf["bbox_visib"]] if "bbox_visib" in inf else None,
                )
            )
        mask_dir = d / "mask_visib"
        return BopImage(
            scene_id=scene_id,
            im_id=im_id,
            K=K,
            depth_scale=depth_scale,
            width=width,
            height=height,
            rgb_path=rgb_path,
            depth_path=depth_path,
            gt=gt,
            mask_dir=mask_dir if mask_dir.is_dir() else None,
        )

    # ------------------------------------------------------------------ targets
    def targets(self) -> list[BopTarget]:
        """Evaluation targets: <root>/test_targets_bop19.json when the split is "test" and the file
        exists, else every (image, object) with gt visib_fract >= 0.1 (all gt without scene_gt_info)."""
        if self._targets is None:
            path = self.root / TARGETS_FILE
            if self.split == "test" and path.is_file():
                raw = _load_json(path, TARGETS_FILE)
                try:
                    self._targets = [
                        BopTarget(int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]), int(r["inst_count"]))
                        for r in raw
                    ]
                except (KeyError, TypeError, ValueError) as e:
                    raise InputError(f"'{path}' must be a list of {{scene_id, im_id, obj_id, inst_count}} ({e})") from e
            else:
                self._targets = self.targets_from_gt()
        return list(self._targets)

    def targets_from_gt(self, min_visib: float = VISIB_MIN) -> list[BopTarget]:
        """Per (scene, image, object) with ground truth, the number of instances whose visib_fract is
        >= ``min_visib`` (every instance where scene_gt_info.json or the value is missing); sorted."""
        out = []
        for s in self.scene_ids():
            _, gts, infos = self._scene(s)
            for key in sorted(gts, key=int):
                counts: dict[int, int] = {}
                for k, g in enumerate(gts[key]):
                    vf = infos[key][k].get("visib_fract") if infos is not None and key in infos else None
                    if vf is None or vf >= min_visib:
                        counts[int(g["obj_id"])] = counts.get(int(g["obj_id"]), 0) + 1
                out += [BopTarget(s, int(key), o, n) for o, n in sorted(counts.items())]
        return out

    def restrict(self, objects: list[int] | None = None, scenes: list[int] | None = None) -> BopDataset:
        """A view of this dataset whose targets keep only ``objects`` / ``scenes`` (None = all)."""
        import copy

        view = copy.copy(self)
        view._targets = [
            t
            for t in self.targets()
            if (objects is None or t.obj_id in set(objects)) and (scenes is None or t.scene_id in set(scenes))
        ]
        return view

    def target_images(self) -> list[tuple[int, int]]:
        """Sorted unique (scene_id, im_id) of the targets."""
        return sorted({(t.scene_id, t.im_id) for t in self.targets()})

    # ------------------------------------------------------------------ models
    def object_model(self, obj_id: int, eval: bool = False) -> ObjectModel:
        """Mesh of ``obj_id`` in metres (models_eval/ with ``eval=True`` when present), cached."""
        obj_id = int(obj_id)
        if obj_id not in self.models:
            raise InputError(
                f"object {obj_id} is not in '{self.root / 'models' / 'models_info.json'}' "
                f"(objects: {sorted(self.models)})"
            )
        info = self.models[obj_id]
        path = info.eval_path if eval and info.eval_path is not None else info.path
        key = (obj_id, str(path))
        if key not in self._models_cache:
            if not path.is_file():
                raise InputError(
                    f"mesh of object {obj_id} not found: '{path}'; BOP expects models/obj_{obj_id:06d}.ply (in mm)"
                )
            from .mesh import load_mesh

            self._models_cache[key] = load_mesh(path, units="mm", object_id=obj_id, label=f"obj_{obj_id:06d}")
        return self._models_cache[key]
