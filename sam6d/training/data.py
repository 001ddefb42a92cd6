"""PEM training data: image sources, template providers and the `PemTrainDataset`
(Official: PEM/provider/training_dataset.py).

Sources (each `len(source)` images, `source.image(i) -> samples.TrainImage`, `source.templates`):

* `BopTrainSource(root, split="train_pbr")`: a BOP folder (models/models_info.json and
  <split>/<scene>/{scene_camera,scene_gt,scene_gt_info}.json, rgb/, depth/, mask_visib/), e.g. what
  `sam6d synth --out DIR` writes (its split is "test" unless told otherwise). Templates: rendered by
  sam6d's renderer for each object mesh (`OnboardingTemplates`), two views like MegaPose's.
* `MegaPoseSource(root)`: MegaPose webdataset shards: `key_to_shard.json` and `shard-XXXXXX.tar`
  (read in place: a header index per tar, then one seek per file; nothing is extracted) or the
  extracted `shard-XXXXXX/` folders; files `<key>.{rgb.jpg,depth.png,camera.json,gt.json,
  gt_info.json,mask_visib.json}`; templates `templates/<gso_id>/{rgb,mask,xyz}_{k}` via
  `gso_models.json` (or `shapenet_models.json`), xyz × 0.1 -> m as the official loader.
* `open_train_source(path)` picks the reader from the folder layout and says what it expected.

`PemTrainDataset(source, cfg, seed)`: item i of epoch e is built from a generator seeded by
(seed, e, i) only, so a sample does not depend on workers, ranks or what ran before (DDP splits and
resumes are exact). Unusable samples are replaced by another random image, up to `max_tries`
times; every item reports how many it replaced (`n_replaced`) and why (`dataset.replaced` in the
process that built it).
"""

from __future__ import annotations

import functools
import json
import os
import tarfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import InputError
from .samples import SampleConfig, TrainImage, TrainInstance, make_sample
from .template_views import MegaPoseTemplates, OnboardingTemplates, decode_image, decode_rgb

__all__ = [
    "BopTrainSource",
    "MegaPoseSource",
    "MegaPoseTemplates",
    "OnboardingTemplates",
    "TarShard",
    "PemTrainDataset",
    "open_train_source",
    "item_seed",
]

_MEGAPOSE_EXTS = ("rgb.jpg", "depth.png", "camera.json", "gt.json", "gt_info.json", "mask_visib.json")


def item_seed(seed: int, epoch: int, index: int) -> int:
    """A 63-bit seed from (seed, epoch, index) (splitmix64 mixing; no Python hash randomisation)."""
    x = int(seed) * 0x9E3779B97F4A7C15 + int(epoch) * 0xBF58476D1CE4E5B9 + int(index) * 0x94D049BB133111EB
    x &= (1 << 64) - 1
    for shift, mul in ((30, 0xBF58476D1CE4E5B9), (27, 0x94D049BB133111EB)):
        x = ((x ^ (x >> shift)) * mul) & ((1 << 64) - 1)
    return (x ^ (x >> 31)) & ((1 << 63) - 1)


# --------------------------------------------------------------------------- BOP
class BopTrainSource:
    """Images of a BOP split that have ground truth; templates rendered from models/ (see module doc)."""

    def __init__(
        self, root: str | Path, split: str = "train_pbr", templates=None, template_cache: str | Path | None = None
    ):
        from ..io.bop_dataset import BopDataset

        self.ds = BopDataset(root, split)
        self.items: list[tuple[int, int]] = []
        self._infos: dict[int, dict] = {}
        for sid in self.ds.scene_ids():
            for iid in self.ds.image_ids(sid):
                if self.ds.image(sid, iid).gt:
                    self.items.append((sid, iid))
        if not self.items:
            raise InputError(
                f"no image with ground truth under '{self.ds.split_dir}'; a BOP training split "
                "needs <scene>/scene_gt.json entries"
            )
        if templates is None:
            cache = template_cache if template_cache is not None else self.ds.root / "train_templates"
            templates = OnboardingTemplates(
                {oid: (lambda oid=oid: self.ds.object_model(oid)) for oid in self.ds.models}, cache_dir=cache
            )
        self.templates = templates

    def __len__(self) -> int:
        return len(self.items)

    def _valid_counts(self, sid: int) -> dict:
        if sid not in self._infos:
            p = self.ds.scene_dir(sid) / "scene_gt_info.json"
            self._infos[sid] = json.loads(p.read_text()) if p.is_file() else {}
        return self._infos[sid]

    def image(self, i: int) -> TrainImage:
        sid, iid = self.items[i]
        im = self.ds.image(sid, iid)
        infos = self._valid_counts(sid).get(str(iid), [])
        inst = []
        for g in im.gt:
            info = infos[g.gt_index] if g.gt_index < len(infos) else {}
            n_valid = int(info.get("px_count_valid", info.get("px_count_visib", g.px_count_visib or 0)))
            inst.append(
                TrainInstance(
                    obj_id=g.obj_id,
                    R=g.R,
                    t=g.t,
                    visib_fract=float(g.visib_fract or 0.0),
                    px_count_valid=n_valid,
                    mask_visib=functools.partial(im.mask_visib, g.gt_index),
                )
            )
        return TrainImage(key=f"{sid:06d}/{iid:06d}", K=im.K, rgb=im.rgb, depth=im.depth, instances=inst)


# --------------------------------------------------------------------------- MegaPose
class TarShard:
    """Random access to the members of one tar file without extracting it.

    The index (member name -> (offset, size)) is built from the headers on first use; reads are
    one seek + read on a handle opened per process (safe after a DataLoader fork).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._index: dict[str, tuple[int, int]] | None = None
        self._fh: Any = None
        self._pid = -1

    def index(self) -> dict[str, tuple[int, int]]:
        if self._index is None:
            idx = {}
            with tarfile.open(self.path, "r:") as tf:  # uncompressed: headers only, seeking
                for m in tf:
                    if m.isfile():
                        idx[m.name.split("/")[-1]] = (m.offset_data, m.size)
            self._index = idx
        return self._index

    def read(self, name: str) -> bytes:
        off, size = self.index()[name]
        if self._fh is None or self._pid != os.getpid():
            self._fh, self._pid = open(self.path, "rb"), os.getpid()
        self._fh.seek(off)
        return self._fh.read(size)

    def __getstate__(self):
        return {"path": self.path, "_index": self._index, "_fh": None, "_pid": -1}


class MegaPoseSource:
    """MegaPose `train_pbr_web` shards (see the module doc). `root` holds key_to_shard.json."""

    def __init__(self, root: str | Path, templates=None, keys: list[str] | None = None):
        self.root = Path(root)
        k2s = self.root / "key_to_shard.json"
        if not k2s.is_file():
            raise InputError(
                f"'{self.root}' is not a MegaPose shard folder: expected key_to_shard.json and "
                "shard-XXXXXX.tar (or shard-XXXXXX/) beside it"
            )
        table = json.loads(k2s.read_text())
        self.key_to_shard = {str(k): int(v) for k, v in table.items()}
        self.keys = sorted(self.key_to_shard) if keys is None else list(keys)
        self._shards: dict[int, TarShard | Path] = {}
        if templates is None:
            base = self.root.parent
            for name in ("gso_models.json", "shapenet_models.json"):
                for cand in (base / name, self.root / name, base.parent / name):
                    if cand.is_file():
                        templates = MegaPoseTemplates(base / "templates", cand)
                        break
                if templates is not None:
                    break
        if templates is None:
            raise InputError(
                f"no templates for '{self.root}': expected ../templates/ and gso_models.json or "
                "shapenet_models.json next to the shard folder (or pass templates=)"
            )
        self.templates = templates

    def __len__(self) -> int:
        return len(self.keys)

    def _shard(self, n: int):
        if n not in self._shards:
            tar = self.root / f"shard-{n:06d}.tar"
            folder = self.root / f"shard-{n:06d}"
            if tar.is_file():
                self._shards[n] = TarShard(tar)
            elif folder.is_dir():
                self._shards[n] = folder
            else:
                raise InputError(f"shard {n} of '{self.root}' not found: expected {tar.name} or {folder.name}/")
        return self._shards[n]

    def read(self, key: str, ext: str) -> bytes:
        s = self._shard(self.key_to_shard[key])
        if isinstance(s, TarShard):
            return s.read(f"{key}.{ext}")
        return (s / f"{key}.{ext}").read_bytes()

    def image(self, i: int) -> TrainImage:
        from ..io.rle import rle_to_mask

        key = self.keys[i]
        cam = json.loads(self.read(key, "camera.json"))
        gts = json.loads(self.read(key, "gt.json"))
        infos = json.loads(self.read(key, "gt_info.json"))
        K = np.asarray(cam["cam_K"], np.float64).reshape(3, 3)
        scale = float(cam.get("depth_scale", 1.0))
        masks: dict[str, Any] = {}

        def mask(k: int):
            if not masks:
                masks.update(json.loads(self.read(key, "mask_visib.json")))
            rle = masks.get(str(k))
            return None if rle is None else rle_to_mask(rle)

        inst = [
            TrainInstance(
                obj_id=int(g["obj_id"]),
                R=np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3),
                t=np.asarray(g["cam_t_m2c"], np.float64) / 1000.0,
                visib_fract=float(infos[k].get("visib_fract", 0.0)),
                px_count_valid=int(infos[k].get("px_count_valid", 0)),
                mask_visib=functools.partial(mask, k),
            )
            for k, g in enumerate(gts)
        ]
        return TrainImage(
            key=key,
            K=K,
            rgb=lambda: decode_rgb(self.read(key, "rgb.jpg")),
            depth=lambda: decode_image(self.read(key, "depth.png")).astype(np.float32) * scale / 1000.0,
            instances=inst,
        )


def open_train_source(path: str | Path, split: str | None = None, **kw):
    """A training source from its folder layout: MegaPose (key_to_shard.json) or BOP (models/ + split)."""
    p = Path(path)
    if (p / "key_to_shard.json").is_file():
        return MegaPoseSource(p, **kw)
    if (p / "train_pbr_web" / "key_to_shard.json").is_file():
        return MegaPoseSource(p / "train_pbr_web", **kw)
    if (p / "models" / "models_info.json").is_file():
        splits = [split] if split else [s for s in ("train_pbr", "train", "test") if (p / s).is_dir()]
        if splits:
            return BopTrainSource(p, splits[0], **kw)
    raise InputError(
        f"'{p}' is neither a BOP dataset (models/models_info.json and a split folder such as "
        "train_pbr/<scene>/scene_gt.json, e.g. `sam6d synth --out DIR`) nor MegaPose shards "
        "(key_to_shard.json with shard-XXXXXX.tar)"
    )


# --------------------------------------------------------------------------- dataset
@dataclass
class _Epoch:
    value: int = 0


class PemTrainDataset(Dataset):
    """Map-style dataset of official training samples (dicts of `samples.SAMPLE_KEYS` + n_replaced).

    length: items per epoch (official: iters_per_epoch · batch, drawn with replacement from the
    images); default one per image, in a per-epoch permutation.
    """

    def __init__(
        self, source, cfg: SampleConfig = SampleConfig(), seed: int = 0, length: int | None = None, max_tries: int = 50
    ):
        if len(source) == 0:
            raise InputError("the training source has no images")
        self.source, self.cfg, self.seed = source, cfg, int(seed)
        self.length = int(length) if length else len(source)
        self.max_tries = int(max_tries)
        self.epoch = _Epoch()
        self.replaced: Counter = Counter()

    def set_epoch(self, epoch: int) -> None:
        self.epoch.value = int(epoch)

    def __len__(self) -> int:
        return self.length

    def image_index(self, index: int, epoch: int | None = None) -> int:
        n = len(self.source)
        epoch = self.epoch.value if epoch is None else int(epoch)
        cached = getattr(self, "_order", None)
        if cached is None or cached[0] != epoch:  # one draw per epoch (and per worker)
            g = torch.Generator().manual_seed(item_seed(self.seed, epoch, -1))
            order = (
                torch.randperm(n, generator=g) if self.length <= n else torch.randint(n, (self.length,), generator=g)
            )
            self._order = cached = (epoch, order)
        return int(cached[1][index])

    def __getitem__(self, index: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        """Item `index` of the current epoch, or of epoch e when given `(e, index)` (trainer samplers)."""
        epoch, index = (int(index[0]), int(index[1])) if isinstance(index, tuple) else (self.epoch.value, int(index))
        g = torch.Generator().manual_seed(item_seed(self.seed, epoch, index))
        img = self.image_index(index, epoch)
        for tries in range(self.max_tries):
            sample, reason = make_sample(self.source.image(img), self.source.templates, self.cfg, g)
            if sample is not None:
                sample["n_replaced"] = torch.tensor(tries)
                return sample
            self.replaced[reason] += 1
            img = int(torch.randint(len(self.source), (1,), generator=g))
        raise InputError(
            f"{self.max_tries} samples in a row were unusable ({dict(self.replaced)}); check the "
            "dataset (visible masks, depth, templates)"
        )
