"""Does "found" mean found? An absent object, and the visible instances, against the threshold.

    python benchmarks/absent_object.py                 # 3 presets x 14 scenes (42), preset builtin
    python benchmarks/absent_object.py --scenes 4 --presets tless-like --set pose.ppf_max_segments=8

Makes lmo-like / tless-like / ycbv-like scenes with seeds of their own (300, 301, 302: neither the
accuracy benchmark's nor the confidence calibration's), onboards each set's objects plus two
objects of no target set: a 64 mm torus, a shape in none of the scenes, and the 50 mm cube of issue
11 (cubes of 4-15 cm are among the scenes' distractors, so a cube pose may sit on a real cube). It
runs the pipeline on every image and prints, per preset and in all, against the preset's display
threshold (issue 11 targets in brackets):

* absent: scenes where the torus gets a pose at or above the threshold (<= 5 %), and the cube;
* found: ground-truth instances at least half visible (visib_fract >= 0.5) with a shown pose of
  their object within MSSD 0.1 x diameter (>= 90 %);
* shown poses, the share of them that are correct, and seconds per image, with the CPU.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SEEDS = {"lmo-like": 300, "tless-like": 301, "ycbv-like": 302}
CUBE_ID = 998


def check_set(root: Path, preset: str, settings: list[str] | None) -> dict:
    """Counts for one dataset (every image of it)."""
    from calibrate_confidence import ABSENT_ID, absent_object
    from tqdm import tqdm

    from sam6d import SAM6D
    from sam6d.eval.pose_errors import SymmetricPoints, mssd_matrix
    from sam6d.eval.symmetry import symmetry_transforms
    from sam6d.io.bop_dataset import BopDataset

    ds = BopDataset(root)
    model = SAM6D.from_preset(preset, settings=settings)
    threshold = model.config.pose_threshold
    cache = ROOT / "out" / "cache"
    obj_ids = sorted(ds.models)
    tpls = [model.onboard(ds.object_model(o), cache_dir=cache) for o in obj_ids]
    tpls.append(model.onboard(absent_object("torus", ABSENT_ID), cache_dir=cache))
    tpls.append(model.onboard(absent_object("cube", CUBE_ID), cache_dir=cache))
    sym = {}
    for o in obj_ids:
        m = ds.object_model(o)
        pick = np.random.default_rng(0).choice(len(m.vertices), min(len(m.vertices), 1000), replace=False)
        sym[o] = SymmetricPoints(m.vertices[pick], symmetry_transforms(ds.models[o]))
    n = {"images": 0, "absent": 0, "cube": 0, "visible": 0, "found": 0, "shown": 0, "shown_correct": 0}
    seconds, scores, correct = [], [], []
    names = {o: ds.object_model(o).label or str(o) for o in obj_ids}
    by_object = {names[o]: [0, 0] for o in obj_ids}  # label -> [visible, found]
    for sid, iid in tqdm(ds.target_images(), desc=root.name, unit="img"):
        img = ds.image(sid, iid)
        t0 = time.perf_counter()
        poses = model.run(img.observation(), tpls).poses
        seconds.append(time.perf_counter() - t0)
        shown = poses.scores >= threshold
        n["images"] += 1
        n["absent"] += int(np.any(shown & (poses.object_ids == ABSENT_ID)))
        n["cube"] += int(np.any(shown & (poses.object_ids == CUBE_ID)))
        for o in obj_ids:
            gts = [g for g in img.gt if g.obj_id == o]
            mine = np.nonzero(shown & (poses.object_ids == o))[0]
            n["shown"] += len(mine)
            if not gts:
                scores += list(poses.scores[mine])
                correct += [False] * len(mine)
                continue
            err = np.full((len(mine), len(gts)), np.inf)
            if len(mine):
                gR, gt = np.stack([g.R for g in gts]), np.stack([g.t for g in gts])
                err = mssd_matrix(poses.R[mine], poses.t[mine], gR, gt, sym[o])
            ok = err < 0.1 * ds.models[o].diameter
            n["shown_correct"] += int(ok.any(1).sum())
            scores += list(poses.scores[mine])
            correct += list(ok.any(1)) if len(gts) else [False] * len(mine)
            for k, g in enumerate(gts):
                if (g.visib_fract or 0.0) >= 0.5:
                    n["visible"] += 1
                    n["found"] += int(ok[:, k].any())
                    by_object[names[o]][0] += 1
                    by_object[names[o]][1] += int(ok[:, k].any())
    n["s_per_image"] = float(np.mean(seconds)) if seconds else 0.0
    n["threshold"] = threshold
    n["found_by_object"] = by_object
    n["scores"], n["correct"] = [float(v) for v in scores], [bool(v) for v in correct]
    return n


def main() -> None:
    from accuracy import cpu_info, ensure_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=list(SEEDS))
    ap.add_argument("--scenes", type=int, default=14, help="scenes per preset, one image each (default 14)")
    ap.add_argument("--preset", default="builtin", help="pipeline preset")
    ap.add_argument("--set", action="append", default=None, metavar="KEY=VALUE", help="preset settings")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "absent")
    ap.add_argument("--workers", type=int, default=2, help="processes making the scenes")
    args = ap.parse_args()
    cpu = cpu_info()
    print(f"cpu: {cpu['model']} ({' '.join(cpu['simd_flags'])}), {cpu['cpu_count']} cores; pipeline {args.preset}")
    rows = {}
    for p in args.presets:
        root, _ = ensure_dataset(p, args.out / "data" / p, args.scenes, 1, args.workers, seed=SEEDS.get(p, 300))
        rows[p] = check_set(root, args.preset, args.set)
    total = {
        k: sum(r[k] for r in rows.values())
        for k in ("images", "absent", "cube", "visible", "found", "shown", "shown_correct")
    }
    pct = lambda a, b: f"{100 * a / max(b, 1):.0f} %"  # noqa: E731
    lines = [
        "| set | scenes | absent torus shown [<= 5 %] | 50 mm cube shown | found, visib >= 0.5 [>= 90 %] "
        "| shown (correct) | s/image |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in [*rows.items(), ("all", total)]:
        s = f"{r['s_per_image']:.2f}" if "s_per_image" in r else ""
        lines.append(
            f"| {name} | {r['images']} | {r['absent']} ({pct(r['absent'], r['images'])}) | "
            f"{r['cube']} ({pct(r['cube'], r['images'])}) | "
            f"{r['found']}/{r['visible']} ({pct(r['found'], r['visible'])}) | "
            f"{r['shown']} ({pct(r['shown_correct'], r['shown'])}) | {s} |"
        )
    table = "\n".join(lines)
    print(f"\nthreshold {next(iter(rows.values()))['threshold']}\n{table}")
    for name, r in rows.items():
        found = ", ".join(f"{k} {f}/{v}" for k, (v, f) in r["found_by_object"].items())
        print(f"found by object, {name}: {found}")
    from sam6d.pose.confidence import reliability_table

    conf = np.concatenate([r["scores"] for r in rows.values()])
    ok = np.concatenate([r["correct"] for r in rows.values()]).astype(bool)
    print(f"\nreliability of the shown poses of the present objects ({len(conf)}): bin  n  confidence  accuracy  gap")
    for row in reliability_table(conf, ok):
        flag = "" if row["n"] < 20 or row["gap"] <= 0.1 else "  <-- gap > 0.1"
        print(f"  {row['bin']}  {row['n']:5d}  {row['confidence']:.3f}  {row['accuracy']:.3f}  {row['gap']:.3f}{flag}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "absent.json").write_text(json.dumps({"cpu": cpu, "rows": rows, "all": total}, indent=1))


if __name__ == "__main__":
    main()
