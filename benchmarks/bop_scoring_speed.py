"""Seconds per image of BOP19 scoring (MSSD+MSPD, and with VSD) on a synthetic 640x480 dataset.

20 images x 5 objects (one continuous + discrete symmetric cylinder: 630 symmetries, one box with a
discrete symmetry, three procedural meshes) x 5 noisy estimates per object.

    .venv/bin/python benchmarks/bop_scoring_speed.py [--images 20] [--estimates 5]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np  # noqa: E402


@dataclass
class _Image:
    scene_id: int
    im_id: int
    K: np.ndarray
    width: int
    height: int
    gt: list
    depth_map: np.ndarray

    def depth(self) -> np.ndarray:
        return self.depth_map


class _MemoryDataset:
    """In-memory stand-in with the BopDataset interface."""

    def __init__(self, objects, infos, images):
        self._objects, self.models = objects, infos
        self._images = {(im.scene_id, im.im_id): im for im in images}

    def object_model(self, obj_id, eval=False):
        return self._objects[obj_id]

    def image(self, scene_id, im_id):
        return self._images[(scene_id, im_id)]

    def targets(self):
        from sam6d.io.bop_dataset import BopTarget

        return [BopTarget(s, i, g.obj_id, 1) for (s, i), im in sorted(self._images.items()) for g in im.gt]

    def target_images(self):
        return sorted(self._images)


def _objects():
    import trimesh

    from sam6d.data import procedural
    from sam6d.types import ObjectModel

    objs = {o.object_id: o for o in procedural.demo_objects()}  # ids 1, 2, 3
    cyl = trimesh.creation.cylinder(radius=0.035, height=0.1, sections=96).subdivide().subdivide()
    objs[4] = ObjectModel(cyl.vertices, cyl.faces, object_id=4)
    box = trimesh.creation.box((0.12, 0.07, 0.04)).subdivide().subdivide().subdivide()
    objs[5] = ObjectModel(box.vertices, box.faces, object_id=5)
    return objs


def build(n_images: int, n_est: int, seed: int = 0):
    from sam6d.geometry.transforms import rotation_about_axis
    from sam6d.io.bop_dataset import BopModelInfo
    from sam6d.render import make_renderer
    from sam6d.types import GroundTruth

    rng = np.random.default_rng(seed)
    objs = _objects()
    flip = np.eye(4)
    flip[:3, :3] = rotation_about_axis([1, 0, 0], np.pi)
    flip_z = np.eye(4)
    flip_z[:3, :3] = rotation_about_axis([0, 0, 1], np.pi)
    infos = {o: BopModelInfo(o, m.diameter, path=None) for o, m in objs.items()}
    infos[4].symmetries_discrete = [flip]
    infos[4].symmetries_continuous = [{"axis": np.array([0, 0, 1.0]), "offset": np.zeros(3)}]
    infos[5].symmetries_discrete = [flip_z]
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    renderer = make_renderer("auto")
    images, rows = [], []
    xy = np.array([[-0.15, -0.08], [0.0, -0.08], [0.15, -0.08], [-0.08, 0.08], [0.08, 0.08]])
    for im in range(n_images):
        gts = []
        for k, o in enumerate(sorted(objs)):
            axis = rng.normal(size=3)
            R = rotation_about_axis(axis / np.linalg.norm(axis), rng.uniform(0, np.pi))
            t = np.array([*xy[k] + rng.normal(0, 0.01, 2), 0.7 + rng.normal(0, 0.02)])
            gts.append(GroundTruth(o, R, t, k, 1.0))
        models = [objs[g.obj_id] for g in gts]
        out = renderer.render(
            models, np.stack([g.R for g in gts])[None], np.stack([g.t for g in gts])[None], K, 640, 480
        )
        depth = out.depth[0] + (out.depth[0] > 0) * rng.normal(0, 0.001, out.depth[0].shape).astype(np.float32)
        images.append(_Image(0, im, K, 640, 480, gts, depth.astype(np.float32)))
        for g in gts:
            for e in range(n_est):
                noise = rotation_about_axis(rng.normal(size=3), rng.normal(0, 0.05 * e + 1e-3))
                rows.append(
                    {
                        "scene_id": 0,
                        "im_id": im,
                        "obj_id": g.obj_id,
                        "score": float(rng.uniform()),
                        "R": noise @ g.R,
                        "t": g.t + rng.normal(0, 0.003 * e + 1e-4, 3),
                        "time": 1.0,
                    }
                )
    return _MemoryDataset(objs, infos, images), rows, renderer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=20)
    ap.add_argument("--estimates", type=int, default=5)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(2)
    from sam6d.eval.bop_scoring import score_bop19

    ds, rows, renderer = build(args.images, args.estimates)
    n_vert = {o: len(m.vertices) for o, m in ds._objects.items()}
    print(f"{args.images} images x 5 objects x {args.estimates} estimates, 640x480; vertices {n_vert}")
    score_bop19(
        ds, rows[: 5 * args.estimates], metrics=("mssd", "mspd", "vsd"), renderer=renderer, progress=False
    )  # warm-up (caches, GL context)
    for metrics in (("mssd", "mspd"), ("vsd", "mssd", "mspd")):
        t0 = time.perf_counter()
        s = score_bop19(ds, rows, metrics=metrics, renderer=renderer, progress=False)
        dt = (time.perf_counter() - t0) / args.images
        print(
            f"{'+'.join(metrics):>14}: {dt:.3f} s/image  (AR {s['bop19_average_recall']:.3f}; "
            + ", ".join(f"{m} {s[f'bop19_average_recall_{m}']:.3f}" for m in metrics)
            + ")"
        )


if __name__ == "__main__":
    main()
