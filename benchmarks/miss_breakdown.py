"""Where is each missed instance lost? The stages of the scene-level pose stage, per object.

    python benchmarks/miss_breakdown.py                          # the sets absent_object.py made
    python benchmarks/miss_breakdown.py --datasets out/absent/data/tless-like --set pose.keep_per_object=16

For every ground-truth instance at least ``--min-visib`` visible, the furthest stage a pose of it
reached (MSSD to it under the tolerance, in object diameters):

* raw: among the object's hypotheses before verification (PPF, template ICP; 0.15 d: ICP has not
  run yet);
* verified: among the checked and refined candidates the interpretation chooses from (0.1 d);
* returned: a pose the interpretation accepted, at any confidence (0.1 d);
* shown: ... at or above the preset's display threshold.

Each step's loss says what to work on: hypotheses (proposals, PPF), refinement and verification,
the interpretation's choice among an object's poses (a wrong turn accepted instead), or the
confidence. Prints one table per set with the CPU; ``--json`` also writes each instance's row.
Run ``benchmarks/absent_object.py`` once first to make the default sets (or pass BOP sets); only
the sets' own objects are onboarded here (not that script's absent torus and cube).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("raw", "verified", "returned", "shown")
TOLERANCE = {"raw": 0.15, "verified": 0.1, "returned": 0.1, "shown": 0.1}  # MSSD / diameter


def _nearest(R: np.ndarray, t: np.ndarray, gt, sym, diameter: float) -> float:
    """Smallest MSSD (in diameters) of poses R (H,3,3), t (H,3) to one ground-truth pose."""
    from sam6d.eval.pose_errors import mssd_matrix

    if not len(R):
        return np.inf
    return float(mssd_matrix(R, t, gt.R[None], gt.t[None], sym)[:, 0].min() / diameter)


def breakdown(root: Path, preset: str, settings: list[str], min_visib: float) -> list[dict]:
    """One row per ground-truth instance of ``root`` at least ``min_visib`` visible."""
    from tqdm import tqdm

    from sam6d import SAM6D
    from sam6d.eval.pose_errors import SymmetricPoints
    from sam6d.eval.symmetry import symmetry_transforms
    from sam6d.io.bop_dataset import BopDataset

    ds = BopDataset(root)
    threshold = SAM6D.from_preset(preset, settings=settings or None).config.pose_threshold
    model = SAM6D.from_preset(preset, settings=[*settings, "pose_threshold=0.0"])
    estimator = model.pose_estimator
    if not hasattr(estimator, "last_hypotheses"):
        raise SystemExit(f"preset {preset!r} has no scene-level pose stage (try builtin): nothing to break down")
    obj_ids = sorted(ds.models)
    tpls = [model.onboard(ds.object_model(o), cache_dir=ROOT / "out" / "cache") for o in obj_ids]
    sym, names = {}, {}
    for o in obj_ids:
        m = ds.object_model(o)
        pick = np.random.default_rng(0).choice(len(m.vertices), min(len(m.vertices), 1000), replace=False)
        sym[o] = SymmetricPoints(m.vertices[pick], symmetry_transforms(ds.models[o]))
        names[o] = m.label or str(o)
    rows = []
    for sid, iid in tqdm(ds.target_images(), desc=root.name, unit="img"):
        img = ds.image(sid, iid)
        poses = model.run(img.observation(), tpls).poses
        for gi, g in enumerate(img.gt):
            if g.obj_id not in sym or (g.visib_fract or 0.0) < min_visib:
                continue
            d = ds.models[g.obj_id].diameter
            raw = estimator.last_hypotheses.get(g.obj_id)
            cands = [c for c in estimator.last_candidates if c.object_id == g.obj_id]
            mine = poses.object_ids == g.obj_id
            shown = mine & (poses.scores >= threshold)
            errors = {
                "raw": _nearest(raw[0], raw[1], g, sym[g.obj_id], d) if raw is not None else np.inf,
                "verified": min((_nearest(c.R, c.t, g, sym[g.obj_id], d) for c in cands), default=np.inf),
                "returned": _nearest(poses.R[mine], poses.t[mine], g, sym[g.obj_id], d),
                "shown": _nearest(poses.R[shown], poses.t[shown], g, sym[g.obj_id], d),
            }
            row = {"scene": int(sid), "image": int(iid), "gt": gi, "object": names[g.obj_id]}
            row["visib"] = round(float(g.visib_fract), 3)
            row.update({k: bool(v < TOLERANCE[k]) for k, v in errors.items()})
            row.update({f"{k}_error": round(v, 3) if np.isfinite(v) else None for k, v in errors.items()})
            rows.append(row)
    return rows


def table(rows: list[dict], by: str = "object") -> str:
    """Markdown: per value of ``by`` and in all, instances and how many reach each stage."""
    lines = [f"| {by} | instances | " + " | ".join(STAGES) + " |", "|---|---|" + "---|" * len(STAGES)]
    groups = sorted({r[by] for r in rows}) + ["all"]
    for name in groups:
        rs = [r for r in rows if name in ("all", r[by])]
        counts = [sum(r[k] for r in rs) for k in STAGES]
        lines.append(f"| {name} | {len(rs)} | " + " | ".join(f"{c} ({c / max(len(rs), 1):.0%})" for c in counts) + " |")
    return "\n".join(lines)


def main() -> None:
    from accuracy import cpu_info

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--datasets", nargs="+", type=Path, help="BOP sets (default: those of absent_object.py)")
    p.add_argument("--preset", default="builtin")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--min-visib", type=float, default=0.5)
    p.add_argument("--json", type=Path, help="write every instance's row here")
    a = p.parse_args()
    sets = a.datasets or sorted((ROOT / "out" / "absent" / "data").glob("*-like"))
    if not sets:
        raise SystemExit("no datasets: run benchmarks/absent_object.py first, or pass --datasets")
    cpu = cpu_info()
    flags = " ".join(cpu["simd_flags"])
    print(f"cpu: {cpu['model']} ({flags}), {cpu['cpu_count']} cores; preset {a.preset} {' '.join(a.settings)}")
    every = []
    for root in sets:
        rows = breakdown(root, a.preset, a.settings, a.min_visib)
        print(f"\n{root.name} (instances with visib_fract >= {a.min_visib}):\n{table(rows)}")
        every += [{"set": root.name, **r} for r in rows]
    if len(sets) > 1:
        print(f"\nall sets:\n{table(every, by='set')}")
    if a.json:
        a.json.write_text(json.dumps(every, indent=1))


if __name__ == "__main__":
    main()
