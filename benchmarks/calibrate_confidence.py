"""Fit and check the scene-level pose confidence on BOP-format synthetic data with ground truth.

    python benchmarks/calibrate_confidence.py --write                 # makes the default sets
    python benchmarks/calibrate_confidence.py --platt --fit-on all --write  # then rescale on them

The default calibration sets are lmo-like / tless-like / ycbv-like with seeds 100, 101, 102 (4 scenes
x 3 images each; neither the accuracy benchmark's seeds nor absent_object.py's), made under
OUT/data/<preset> unless complete there; ``--datasets`` evaluates BOP-format sets of your own.

For every image it runs the pipeline (default preset ``builtin-scene``), labels every verified
hypothesis of the pose stage correct when its MSSD to a ground-truth instance of the same object is
below 0.1 x the diameter (symmetries from models_info.json), fits the logistic confidence on the
even scenes of each dataset and prints the reliability table of the *accepted* poses of the odd
(held-out) scenes, then of all. Accepted means returned by the scene interpretation at any
confidence (the pipeline threshold is lowered for the run): that is the population a threshold is
then applied to, so ``--platt`` rescales the confidence on it; *shown* poses are those at or above
the preset's threshold. It also onboards an object that is in none of the scenes (a 64 mm
torus), fits its hypotheses as wrong ones, and counts the images where it gets a pose above the
threshold. ``--write`` stores the fitted
model in ``sam6d/pose/confidence_default.json`` (the package default).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def cpu_line() -> str:
    """CPU model and its SIMD flags, as benchmarks/accuracy.py reports them."""
    from accuracy import cpu_info

    info = cpu_info()
    return f"{info['model']} ({' '.join(info['simd_flags'])}), {info['cpu_count']} cores"


CAL_SEEDS = {"lmo-like": 100, "tless-like": 101, "ycbv-like": 102}  # the default calibration sets
ABSENT_ID = 999  # the absent object: every hypothesis of it is wrong, and is fitted as such


def absent_object(shape: str = "torus", object_id: int = ABSENT_ID):
    """An object for the "not found" check: a 64 mm torus (tube 16 mm), a shape in none of the
    synthetic scenes, or the 50 mm cube of issue 11. Cubes of 4-15 cm are among the scenes'
    distractors, so a cube "hit" may sit on a real cube; the torus is the honest absent object."""
    import trimesh

    from sam6d.types import ObjectModel

    mesh = trimesh.creation.torus(0.024, 0.008) if shape == "torus" else trimesh.creation.box((0.05, 0.05, 0.05))
    return ObjectModel(
        np.asarray(mesh.vertices, np.float32),
        np.asarray(mesh.faces),
        object_id=object_id,
        label=f"absent-{shape}",
        vertex_colors=np.full((len(mesh.vertices), 3), 160, np.uint8),
    )


def collect(
    dataset_dir: Path, preset: str, max_images: int | None, with_absent: bool, settings: list[str] | None = None
) -> dict:
    """Features, labels and acceptance of every verified hypothesis of every target image."""
    from dataclasses import replace

    from sam6d import SAM6D
    from sam6d.eval.pose_errors import SymmetricPoints, mssd_matrix
    from sam6d.eval.symmetry import symmetry_transforms
    from sam6d.io.bop_dataset import BopDataset
    from sam6d.pose.confidence import FEATURES

    ds = BopDataset(dataset_dir)
    model = SAM6D.from_preset(preset, settings=settings)
    threshold = model.config.pose_threshold
    model.config = replace(model.config, pose_threshold=0.0)  # every pose the interpretation accepts
    images = ds.target_images()[:max_images]
    obj_ids = sorted({t.obj_id for t in ds.targets()})
    cache = ROOT / "out" / "cache"
    tpls = {o: model.onboard(ds.object_model(o), cache_dir=cache) for o in obj_ids}
    absent = model.onboard(absent_object(), cache_dir=cache) if with_absent else None
    sps = {}
    for o in obj_ids:
        m = ds.object_model(o)
        pts = m.vertices[np.random.default_rng(0).choice(len(m.vertices), min(len(m.vertices), 1000), replace=False)]
        sps[o] = SymmetricPoints(pts, symmetry_transforms(ds.models[o]))
    labels = ("correct", "accepted", "shown", "confidence", "scene", "object", "source", "image", "absent_hit")
    rows: dict[str, list] = {k: [] for k in (*FEATURES, *labels, "turn_margin")}
    times = []
    from tqdm import tqdm

    for sid, iid in tqdm(images, desc=dataset_dir.name, unit="img"):
        img = ds.image(sid, iid)
        obs = img.observation()
        use = [tpls[o] for o in obj_ids] + ([absent] if absent is not None else [])
        t0 = time.perf_counter()
        res = model.run(obs, use)
        times.append(time.perf_counter() - t0)
        stage = model.pose_estimator
        poses = res.poses
        rows["absent_hit"].append(bool(np.any((poses.object_ids == ABSENT_ID) & (poses.scores >= threshold))))
        for c in stage.last_candidates:
            if (c.object_id not in sps and c.object_id != ABSENT_ID) or c.claims is not None:
                continue  # RGB-only poses (claims) have a capped confidence of their own
            gts = [g for g in img.gt if g.obj_id == c.object_id]
            if gts:
                err = mssd_matrix(
                    c.R, c.t, np.stack([g.R for g in gts]), np.stack([g.t for g in gts]), sps[c.object_id]
                )
                ok = err.min(1) < 0.1 * ds.models[c.object_id].diameter
            else:
                ok = np.zeros(len(c.R), bool)
            acc = np.zeros(len(c.R), bool)
            margins = c.features.get("turn_margin", np.full(len(c.R), np.nan))  # NaN: no near-symmetry turn
            conf = stage.confidence.reported(c.confidence, c.source, margins)  # as the interpretation reports them
            for i in range(len(poses)):
                if poses.object_ids[i] != c.object_id:
                    continue
                hit = np.nonzero(np.all(np.isclose(c.t, poses.t[i], atol=1e-6), 1))[0]
                if len(hit):
                    acc[hit[0]] = True
                    conf[hit[0]] = poses.scores[i]
            for k in FEATURES:
                rows[k] += list(c.features[k])
            rows["turn_margin"] += list(margins)
            rows["correct"] += list(ok)
            rows["accepted"] += list(acc)
            rows["shown"] += list(acc & (conf >= threshold))
            rows["confidence"] += list(conf)
            rows["scene"] += [sid] * len(c.R)
            rows["object"] += [c.object_id] * len(c.R)
            rows["source"] += list(c.source)
            rows["image"] += [len(times) - 1] * len(c.R)
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["seconds_per_image"] = float(np.mean(times)) if times else 0.0
    out["threshold"] = threshold
    return out


def main() -> None:
    from sam6d.pose.confidence import FEATURES, MARGIN_CLIP, feature_matrix, fit_confidence, logit, reliability_table

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", type=Path, default=None, help="BOP sets (default: make CAL_SEEDS)")
    ap.add_argument("--scenes", type=int, default=4, help="scenes per default set")
    ap.add_argument("--images", type=int, default=3, help="images per scene of a default set")
    ap.add_argument("--preset", default="builtin-scene")
    ap.add_argument("--set", action="append", default=None, metavar="KEY=VALUE", help="preset settings")
    ap.add_argument("--max-images", type=int, default=None, help="per dataset")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "calibration")
    ap.add_argument("--write", action="store_true", help="store the fit as the package default")
    ap.add_argument("--no-absent", action="store_true")
    ap.add_argument(
        "--platt",
        action="store_true",
        help="keep the current default's ranking and fit, on the accepted poses, a rescaling of its logit "
        "(a, b) and the terms poses are reported with (--offset-sources, the turn margin): run this after "
        "a first fit, so the accepted poses are the ones it selects",
    )
    ap.add_argument(
        "--offset-sources",
        nargs="*",
        default=["turn"],
        help="hypothesis sources that get a logit offset of their own in --platt (at least 20 accepted poses)",
    )
    ap.add_argument(
        "--fit-on",
        choices=("even", "all"),
        default="even",
        help="scenes the fit sees: even (the odd ones are held out) or all (check it on other sets, "
        "e.g. with benchmarks/absent_object.py)",
    )
    ap.add_argument(
        "--hypotheses", type=Path, default=None, help="refit from a hypotheses.npz this script saved (no run)"
    )
    args = ap.parse_args()
    print(f"cpu: {cpu_line()}")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.datasets is None and args.hypotheses is None:
        from accuracy import ensure_dataset

        args.datasets = [
            ensure_dataset(p, args.out / "data" / p, args.scenes, args.images, 2, seed=s)[0]
            for p, s in CAL_SEEDS.items()
        ]
    if args.hypotheses is not None:
        saved = np.load(args.hypotheses)
        cat = {k: saved[k] for k in saved.files if k != "threshold"}
        threshold = float(saved["threshold"]) if "threshold" in saved.files else 0.5
    else:
        data = []
        for d in args.datasets:
            t0 = time.perf_counter()
            r = collect(d, args.preset, args.max_images, not args.no_absent, args.set)
            print(
                f"{d.name}: {len(r['correct'])} hypotheses, {int(r['correct'].sum())} correct, "
                f"{r['seconds_per_image']:.2f} s/image, absent object posed in {int(r['absent_hit'].sum())}"
                f"/{len(r['absent_hit'])} images ({time.perf_counter() - t0:.0f} s)"
            )
            data.append(r)
        # turn_margin: NaN where the object has no near-symmetry turn
        keys = (
            *FEATURES,
            "correct",
            "accepted",
            "shown",
            "confidence",
            "scene",
            "source",
            "object",
            "image",
            "turn_margin",
        )
        cat = {k: np.concatenate([r[k] for r in data]) for k in keys}
        cat["image"] = cat["image"] + np.concatenate([np.full(len(r["image"]), 10_000 * i) for i, r in enumerate(data)])
        threshold = data[0]["threshold"]
    for src in np.unique(cat["source"]):
        s = cat["source"] == src
        print(
            f"source {src}: {int(s.sum())} hypotheses, {int(cat['correct'][s].sum())} correct, "
            f"{int((cat['accepted'] & s).sum())} accepted of which "
            f"{int((cat['accepted'] & s & cat['correct']).sum())} correct"
        )
    X = feature_matrix(cat, FEATURES)
    y = cat["correct"].astype(float)
    train = (cat["scene"] % 2 == 0) | (args.fit_on == "all")
    fit_scenes = "even scenes" if args.fit_on == "even" else "all scenes"
    set_names = ", ".join(d.name for d in args.datasets or [])
    if args.platt:
        from sam6d.pose.confidence import DEFAULT_CONFIDENCE, ConfidenceModel

        d = DEFAULT_CONFIDENCE
        n_hyp = len(cat["confidence"])
        margin = cat["turn_margin"].astype(np.float64) if "turn_margin" in cat else np.full(n_hyp, np.nan)
        # the plain (ranking) logit of the current default: the reported one less its report shift
        plain = logit(cat["confidence"]) - d.report_shift(cat["source"], margin, n_hyp)
        sel = train & cat["accepted"]
        # a common slope and intercept, a logit offset of each source named in --offset-sources (the
        # winner's curse of a source that keeps the best of many tries), and the turn-margin terms
        named = [s for s in args.offset_sources if (sel & (cat["source"] == s)).sum() >= 20]
        known = ~np.isnan(margin)
        cols = [plain] + [(cat["source"] == s).astype(np.float64) for s in named]
        names = ["logit", *named]
        if (sel & known).sum() >= 20:
            clipped = np.where(known, np.clip(np.nan_to_num(margin), -MARGIN_CLIP, MARGIN_CLIP), 0.0)
            cols += [known.astype(np.float64), clipped]
            names += ["margin_offset", "margin_weight"]
        X_ab = np.stack(cols, 1)
        fit = fit_confidence(X_ab[sel], y[sel], tuple(names), l2=1e-4)
        w = np.asarray(fit.weights) / np.asarray(fit.scale)
        a, b = float(w[0]), float(fit.bias - w @ np.asarray(fit.mean))
        terms = dict(zip(names[1:], (float(v) for v in w[1:])))
        model = ConfidenceModel(
            tuple(a * v for v in d.weights),
            a * d.bias + b,
            d.mean,
            d.scale,
            d.features,
            d.source
            + f"; logit rescaled x{a:.3f} {b:+.3f}, "
            + ", ".join(f"{k} {v:+.3f}" for k, v in terms.items())
            + f" on {int(sel.sum())} accepted poses of {set_names} ({fit_scenes})",
            tuple((s, terms[s]) for s in named),
            terms.get("margin_offset", 0.0),
            terms.get("margin_weight", 0.0),
        )
        p = 1 / (1 + np.exp(-(X_ab @ w + b)))
    else:
        model = fit_confidence(
            X[train],
            y[train],
            FEATURES,
            source=f"fit on {int(train.sum())} hypotheses of {set_names} ({fit_scenes})",
        )
        p = model(cat)
    test = ~train if args.fit_on == "even" else np.ones(len(y), bool)  # "held-out" = all when fit on all
    for name, sel in (
        ("held-out accepted", test & cat["accepted"]),
        ("held-out shown (at or above the threshold)", test & cat["accepted"] & (p >= threshold)),
        ("held-out all", test),
        ("all accepted (current default)", cat["accepted"]),
        ("all shown (current default)", cat["shown"]),
    ):
        conf = p[sel] if "current" not in name else cat["confidence"][sel]
        print(f"\nreliability, {name} ({int(sel.sum())} poses): bin  n  confidence  accuracy  gap")
        for row in reliability_table(conf, cat["correct"][sel]):
            flag = "" if row["n"] < 20 or row["gap"] <= 0.1 else "  <-- gap > 0.1"
            print(
                f"  {row['bin']}  {row['n']:5d}  {row['confidence']:.3f}  {row['accuracy']:.3f}  {row['gap']:.3f}{flag}"
            )
    absent = cat["object"] == ABSENT_ID
    if absent.any():
        thr = threshold
        held = np.unique(cat["image"][test])
        hit = np.unique(cat["image"][test & absent & (p >= thr)])
        print(
            f"\nabsent object, held-out images with a verified hypothesis at or above {thr} "
            f"(before the interpretation, so at most what is shown): {len(hit)}/{len(held)}"
        )
    np.savez(args.out / "hypotheses.npz", **cat, threshold=threshold)
    (args.out / "confidence.json").write_text(json.dumps(model.to_dict(), indent=1))
    print("\nfitted:", json.dumps(model.to_dict()))
    if args.write:
        (ROOT / "sam6d" / "pose" / "confidence_default.json").write_text(json.dumps(model.to_dict(), indent=1) + "\n")
        print("written to sam6d/pose/confidence_default.json")


if __name__ == "__main__":
    main()
