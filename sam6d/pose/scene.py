"""Scene-level pose stage: hypotheses of every object from several sources, render-based
verification, ICP, a calibrated confidence, and one interpretation of the whole image.

    hypotheses (PPF over the scene cloud; template ICP on segmenter proposals)
      -> render + verify -> keep the best distinct ones per object -> ICP on the depth they cover
      -> render + verify again -> confidence -> scene interpretation (greedy, pixel-exclusive,
         occlusion-aware) -> PoseEstimates

Segmenter proposals and their ISM scores are one source of hypotheses, not a gate: PPF votes over
the whole scene, so an object the segmenter merged with its neighbour is still found.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ..geometry.camera import backproject_pixels
from ..stages import PoseEstimator, StageContext, register_pose_estimator
from ..types import Detections, ObjectModel, ObjectTemplates, Observation, PoseEstimates
from .axis_sweep import prepare_axis, strongest_alternatives, sweep_angles, turned_poses
from .builtin import BuiltinPoseEstimator, diverse_top, frame_tensors, prepare_pose_grid
from .confidence import DEFAULT_CONFIDENCE, ConfidenceModel
from .contest import depth_contest
from .icp import icp_point_to_plane
from .scene_config import Candidates, ScenePoseConfig
from .silhouette import SilhouetteBank, segment_depth_fraction, silhouette_poses, verify_silhouettes
from .verify import (
    FrameEvidence,
    HypothesisRenders,
    hypothesis_features,
    prepare_render_mesh,
    render_hypotheses,
)


def _cached(cache: dict, tpl: ObjectTemplates, build, limit: int = 32):
    """``cache``'s entry for the object of ``tpl`` (by mesh content), built once; the oldest goes at ``limit``."""
    key = tpl.object.content_hash()
    if key not in cache:
        if len(cache) >= limit:
            cache.pop(next(iter(cache)))
        cache[key] = build()
    return cache[key]


def segment_extents(obs: Observation, det: Detections) -> np.ndarray:
    """(N,) robust 3D extent (m) of each detection: the 5-95 % spread of its back-projected depth,
    the largest of the three axes (0 when it has no depth)."""
    from ..geometry.camera import backproject

    out = np.zeros(len(det))
    for i, m in enumerate(det.masks):
        pts = backproject(obs.depth, obs.K, mask=m & (obs.depth > 0))
        if len(pts) >= 10:
            lo, hi = np.percentile(pts[:: max(1, len(pts) // 2000)], [5, 95], axis=0)
            out[i] = float(np.linalg.norm(hi - lo))
    return out


class ScenePoseEstimator(PoseEstimator):
    """Pose stage that interprets the whole scene. Call with (observation, detections, {id: templates});
    ``detections`` are every ISM-scored proposal (any score), used as evidence."""

    name = "scene"
    interprets_scene = True

    def __init__(
        self,
        config: ScenePoseConfig = ScenePoseConfig(),
        device: str | torch.device = "cpu",
        confidence: ConfidenceModel = DEFAULT_CONFIDENCE,
        renderer=None,
        renderer_provider=None,
    ):
        """``renderer``: the renderer of the verification, or ``renderer_provider()`` makes it on first
        use (the pipeline's shared one), else ``make_renderer("auto")``."""
        self.config = config
        self.device = torch.device(device)
        self.confidence = confidence
        self._segments = BuiltinPoseEstimator(config.segments, device=device)
        self._renderer = renderer
        self._renderer_provider = renderer_provider
        self.last_candidates: list[Candidates] = []  # of the last call, for calibration and debugging
        # the raw hypotheses of the last call before verification: object id -> (R (H,3,3), t (H,3) m,
        # source (H,)), for debugging (benchmarks/miss_breakdown.py)
        self.last_hypotheses: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._ppf_models: dict = {}  # object content hash -> PpfModel (lookup tables)
        self._render_meshes: dict = {}  # object content hash -> the mesh verification draws
        self._silhouette_banks: dict = {}  # object content hash -> its SilhouetteBank
        self._label_margins: dict = {}  # the objects' (id, hash, descriptor) -> their label margins

    @property
    def cache_key(self) -> str:
        return f"scene:{self.config!r}"

    @property
    def renderer(self):
        if self._renderer is None and self._renderer_provider is not None:
            self._renderer = self._renderer_provider()
        if self._renderer is None:
            from ..render import make_renderer

            self._renderer = make_renderer("auto")
        return self._renderer

    @renderer.setter
    def renderer(self, renderer) -> None:
        self._renderer = renderer

    def prepare(self, templates: ObjectTemplates) -> None:
        """Per-object work done once at onboarding (stored in ``templates.extras``, cached)."""
        prepare_pose_grid(templates, self.config.segments)
        prepare_render_mesh(templates, self.config.verify)
        if self.config.axis_sweep is not None:
            prepare_axis(templates)
        if "ppf" in self.config.sources:
            from .ppf_source import prepare_ppf

            prepare_ppf(templates, self.config.ppf)

    # -- hypotheses ----------------------------------------------------------------------------
    def segments_for(
        self,
        obs: Observation,
        det: Detections,
        tpl: ObjectTemplates,
        cache: dict,
        n_own: int | None = None,
        n_other: int | None = None,
    ) -> np.ndarray:
        """Detection indices this object is tried on: its best ISM detections (``n_own``, default
        ``segments_per_object``), then the best-scoring detections of any label whose 3D extent fits the
        object (``n_other``, default ``other_segments_per_object``): ISM labels are evidence, not a gate."""
        cfg = self.config
        n_own = cfg.segments_per_object if n_own is None else n_own
        n_other = cfg.other_segments_per_object if n_other is None else n_other
        order = np.argsort(-det.scores, kind="stable")
        own = [i for i in order if det.object_ids[i] == tpl.object_id and det.scores[i] >= cfg.min_segment_score]
        own = own[:n_own]
        if n_other <= 0:
            return np.array(own, np.int64)
        if "extent" not in cache:
            cache["extent"] = segment_extents(obs, det)
        ext = cache["extent"]
        d = tpl.object.diameter
        fits = [i for i in order if i not in own and 0.2 * d <= ext[i] <= 1.15 * d]
        return np.array(own + fits[:n_other], np.int64)

    def _segment_hypotheses(
        self,
        obs: Observation,
        det: Detections,
        tpl: ObjectTemplates,
        idx: np.ndarray,
        depth: torch.Tensor,
        K: torch.Tensor,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        res = self._segments.estimate_batch(obs, list(det.masks[idx]), tpl, depth, K) if len(idx) else []
        rows = [(i, r) for i, r in zip(idx, res) if r is not None]
        if not rows:
            return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
        return (
            np.stack([r[0] for _, r in rows]),
            np.stack([r[1] for _, r in rows]),
            np.array([i for i, _ in rows], np.int64),
        )

    def hypotheses(
        self,
        obs: Observation,
        det: Detections,
        tpl: ObjectTemplates,
        scene_cache: dict,
        depth: torch.Tensor,
        K: torch.Tensor,
    ):
        """(R (H,3,3), t (H,3), source (H,), detection (H,)) from every configured source."""
        Rs, ts, src, dets = [], [], [], []
        cfg = self.config
        segs = self.segments_for(obs, det, tpl, scene_cache)
        if "ppf" in cfg.sources:
            from .ppf_source import ppf_pose_hypotheses

            lookalike = scene_cache.get("label_margins", {}).get(tpl.object_id, np.inf) < cfg.lookalike_margin
            n_other = cfg.lookalike_ppf_other_segments if lookalike else cfg.ppf_other_segments_per_object
            n_hypotheses = cfg.lookalike_ppf_hypotheses if lookalike else cfg.ppf_hypotheses
            wide = cfg.ppf_segments_per_object is not None or n_other is not None
            n_other = n_other if cfg.ppf_max_segments is None else len(det)
            ppf_segs = (
                self.segments_for(obs, det, tpl, scene_cache, cfg.ppf_segments_per_object, n_other) if wide else segs
            )
            n_own = 0  # the own-label segments that ppf_max_segments always keeps (segments_for puts them first)
            if cfg.ppf_max_segments is not None:
                own = (det.object_ids[ppf_segs] == tpl.object_id) & (det.scores[ppf_segs] >= cfg.min_segment_score)
                cap = cfg.segments_per_object if cfg.ppf_segments_per_object is None else cfg.ppf_segments_per_object
                n_own = min(int(np.argmin(np.append(own, False))), cap)
            R, t = ppf_pose_hypotheses(
                obs,
                tpl,
                scene_cache,
                n_hypotheses,
                det.select(ppf_segs),
                cfg.ppf,
                cfg.ppf_per_segment,
                cfg.ppf_pairs_within_segment,
                cfg.ppf_max_segments,
                n_own,
            )
            Rs.append(R)
            ts.append(t)
            src += ["ppf"] * len(R)
            dets.append(np.full(len(R), -1))
        if "segments" in self.config.sources:
            R, t, d = self._segment_hypotheses(obs, det, tpl, segs, depth, K)
            Rs.append(R)
            ts.append(t)
            src += ["segments"] * len(R)
            dets.append(d)
        if not Rs:
            return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, str), np.zeros(0, np.int64)
        return (
            np.concatenate(Rs).reshape(-1, 3, 3),
            np.concatenate(ts).reshape(-1, 3),
            np.array(src, dtype=str),
            np.concatenate(dets).astype(np.int64),
        )

    # -- verification and refinement -------------------------------------------------------------
    def _render_mesh(self, tpl: ObjectTemplates) -> ObjectModel:
        return _cached(self._render_meshes, tpl, lambda: prepare_render_mesh(tpl, self.config.verify))

    def verify(
        self, tpl: ObjectTemplates, R: np.ndarray, t: np.ndarray, frame: FrameEvidence
    ) -> tuple[HypothesisRenders, dict[str, np.ndarray], np.ndarray]:
        r = render_hypotheses(self.renderer, tpl.object, R, t, frame, self.config.verify, self._render_mesh(tpl))
        f = hypothesis_features(r, tpl.object.diameter, self.config.verify)
        return r, f, self.confidence(f)

    def refine(
        self, tpl: ObjectTemplates, R: np.ndarray, t: np.ndarray, r: HypothesisRenders, frame: FrameEvidence
    ) -> tuple[np.ndarray, np.ndarray]:
        """Point-to-plane ICP of each hypothesis on the observed points its render covers."""
        cfg = self.config
        d = tpl.object.diameter
        grid = prepare_pose_grid(tpl, cfg.segments).to(self.device)
        k = np.ones((5, 5), np.uint8)
        gen = np.random.default_rng(cfg.seed)
        R_out, t_out = R.copy(), t.copy()
        pts, rows = [], []
        for h in range(len(R)):
            cover = cv2.dilate(r.mask[h].astype(np.uint8), k) > 0
            zo, zr = r.obs_depth[h], r.depth[h]
            near = cover & (zo > 0) & ((zr == 0) | (np.abs(zo - zr) < cfg.icp_band * d))
            iy, ix = np.nonzero(near)
            if len(iy) < 30:
                continue
            sel = gen.choice(len(iy), cfg.icp_points, replace=len(iy) < cfg.icp_points)
            pts.append(
                backproject_pixels(
                    r.pixel_u[h][ix[sel]].astype(np.float64),
                    r.pixel_v[h][iy[sel]].astype(np.float64),
                    zo[iy[sel], ix[sel]].astype(np.float64),
                    frame.K,
                )
            )
            rows.append(h)
        if not rows:
            return R_out, t_out
        o = torch.from_numpy(np.stack(pts)).to(self.device)
        R0 = torch.from_numpy(R[rows].astype(np.float32)).to(self.device)
        t0 = torch.from_numpy(t[rows].astype(np.float32)).to(self.device)
        R1, t1 = icp_point_to_plane(R0, t0, o, grid, d, cfg.icp)
        R_out[rows], t_out[rows] = R1.cpu().numpy(), t1.cpu().numpy()
        return R_out, t_out

    def object_candidates(
        self,
        obs: Observation,
        det: Detections,
        tpl: ObjectTemplates,
        frame: FrameEvidence,
        scene_cache: dict,
        depth: torch.Tensor,
        K: torch.Tensor,
    ) -> Candidates | None:
        """Hypotheses of one object, checked, the best distinct ones refined and checked again."""
        cfg = self.config
        R, t, src, dets = self.hypotheses(obs, det, tpl, scene_cache, depth, K)
        self.last_hypotheses[tpl.object_id] = (R, t, src)
        if len(R) == 0:
            return None
        r, f, conf = self.verify(tpl, R, t, frame)
        keep = diverse_top(
            torch.from_numpy(R).float(),
            torch.from_numpy(t).float(),
            torch.from_numpy(conf).float(),
            cfg.keep_per_object,
            cfg.distinct_deg,
            cfg.distinct_trans * tpl.object.diameter,
        ).numpy()
        R, t, src, dets = R[keep], t[keep], src[keep], dets[keep]
        R1, t1 = self.refine(tpl, R, t, r.select(keep), frame)
        r1, f1, conf1 = self.verify(tpl, R1, t1, frame)
        return Candidates(tpl.object_id, R1, t1, f1, conf1, r1, src, dets)

    def turned_candidates(self, tpl: ObjectTemplates, best: Candidates, frame: FrameEvidence) -> Candidates | None:
        """The object's best poses turned about its near-symmetry axis (axis_sweep.py), the best
        turns of each refined and checked again; None for an object without one. The turns and the
        turned bases (in ``best.features``) get a "turn_margin": how much better they explain the
        depth than their strongest rival turn (contest.py), which the reported confidence uses."""
        sc = self.config.axis_sweep
        if sc is None or not len(best.R):
            return None
        axis = prepare_axis(tpl)
        angles = sweep_angles(axis, sc)
        if not len(angles):
            return None
        bases = np.argsort(-best.confidence, kind="stable")[: sc.bases]
        R, t = turned_poses(best.R[bases], best.t[bases], axis, angles)
        r, f, conf = self.verify(tpl, R, t, frame)
        rank = f[sc.rank_by] if sc.rank_by else conf
        n = len(angles)
        pick = np.concatenate(
            [b * n + np.argsort(-rank[b * n : (b + 1) * n], kind="stable")[: sc.keep] for b in range(len(bases))]
        )
        # ICP does not turn a body of revolution, so each picked turn is also tried fine_deg either side
        fine = np.radians([-sc.fine_deg, sc.fine_deg])
        Rf, tf = turned_poses(R[pick], t[pick], axis, fine)  # (2m,): each pick's -fine, +fine
        rf, ff, conf_f = self.verify(tpl, Rf, tf, frame)
        R_all, t_all = np.concatenate([R[pick], Rf]), np.concatenate([t[pick], tf])
        r_all = r.select(pick).concat(rf)
        fine_rank = f[sc.fine_rank_by][pick] if sc.fine_rank_by else conf[pick]
        rank_all = np.concatenate([fine_rank, ff[sc.fine_rank_by] if sc.fine_rank_by else conf_f])
        m = len(pick)
        choice = np.stack([np.arange(m), m + 2 * np.arange(m), m + 2 * np.arange(m) + 1])  # (3, m)
        choice = choice[np.argmax(rank_all[choice], axis=0), np.arange(m)]
        R1, t1 = self.refine(tpl, R_all[choice], t_all[choice], r_all.select(choice), frame)
        r1, f1, conf1 = self.verify(tpl, R1, t1, frame)
        # how clearly each turn (and each base, at turn 0) beats the best-scoring turn of its base at
        # least margin_sep_deg away, judged on the pixels where the two renders differ (contest.py)
        alt_angles = np.concatenate([[0.0], angles])
        B = len(bases)
        alt = np.concatenate([best.confidence[bases][:, None], conf.reshape(B, n)], 1)  # (B, 1 + A)
        # alternative k of base b among rivals: k == 0 -> the base (refined), else its turn unrefined.
        # (Refined poses against refined rivals, the picked turns standing in for their unrefined
        # selves, told correct accepted poses from wrong ones less well: AUC 0.86 against 0.89.)
        rivals = best.renders.select(bases).concat(r)
        rival_index = np.concatenate([np.arange(B)[:, None], B + np.arange(B * n).reshape(B, n)], 1)

        def margins(poses: HypothesisRenders, at: np.ndarray, base: np.ndarray) -> np.ndarray:
            ks = strongest_alternatives(at, alt[base], alt_angles, sc.margin_sep_deg)
            d, vcfg = tpl.object.diameter, self.config.verify
            return np.array(
                [
                    depth_contest(poses, i, rivals, int(rival_index[b, k]), frame, d, vcfg) if k >= 0 else np.nan
                    for i, (b, k) in enumerate(zip(base, ks))
                ]
            )

        f1["turn_margin"] = margins(r1, angles[pick % n], pick // n)
        base_margin = np.full(len(best.R), np.nan)
        base_margin[bases] = margins(best.renders.select(bases), np.zeros(len(bases)), np.arange(B))
        best.features["turn_margin"] = base_margin
        dets = best.detection[bases][pick // n]
        return Candidates(tpl.object_id, R1, t1, f1, conf1, r1, np.full(len(R1), "turn"), dets)

    def silhouette_candidates(
        self, obs: Observation, det: Detections, tpl: ObjectTemplates, frame: FrameEvidence
    ) -> Candidates | None:
        """RGB-only poses of the object's own best segments that have almost no depth."""
        cfg = self.config
        own = self.segments_for(obs, det, tpl, {}, n_other=0)
        dark = [i for i in own if segment_depth_fraction(obs.depth, det.masks[i]) < cfg.silhouette.max_depth_fraction]
        if not dark:
            return None
        bank = _cached(self._silhouette_banks, tpl, lambda: SilhouetteBank.build(tpl, cfg.silhouette))
        poses = [(i, silhouette_poses(det.masks[i], bank, tpl, obs.K, cfg.silhouette)) for i in dark]
        dets = np.concatenate([np.full(len(p[0]), i) for i, p in poses]).astype(np.int64)
        if not len(dets):
            return None
        R, t = np.concatenate([p[0] for _, p in poses]), np.concatenate([p[1] for _, p in poses])
        r = render_hypotheses(self.renderer, tpl.object, R, t, frame, cfg.verify, self._render_mesh(tpl))
        conf, claims = verify_silhouettes(r, det.masks[dets], cfg.silhouette)
        f = hypothesis_features(r, tpl.object.diameter, cfg.verify)
        return Candidates(tpl.object_id, R, t, f, conf, r, np.full(len(R), "silhouette"), dets, claims)

    def label_margins(self, templates: dict[int, ObjectTemplates]) -> dict[int, float]:
        """matching.ism.label_margins of this set of objects (computed once per set)."""
        from ..matching.ism import label_margins

        key = tuple(sorted((oid, t.object.content_hash(), t.descriptor_name) for oid, t in templates.items()))
        if key not in self._label_margins:
            if len(self._label_margins) >= 8:
                self._label_margins.pop(next(iter(self._label_margins)))
            self._label_margins[key] = label_margins([templates[o] for o in sorted(templates)])
        return self._label_margins[key]

    # -- the stage -------------------------------------------------------------------------------
    def __call__(
        self, obs: Observation, detections: Detections, templates: dict[int, ObjectTemplates]
    ) -> PoseEstimates:
        frame = FrameEvidence.from_observation(obs, self.config.verify)
        depth, K = frame_tensors(obs, self.device)
        scene_cache: dict = {"ppf_models": self._ppf_models, "label_margins": self.label_margins(templates)}
        cands = []
        self.last_hypotheses = {}
        for oid in sorted(templates):
            c = self.object_candidates(obs, detections, templates[oid], frame, scene_cache, depth, K)
            if c is not None:
                cands.append(c)
                turned = self.turned_candidates(templates[oid], c, frame)
                if turned is not None:
                    cands.append(turned)
            if "silhouette" in self.config.sources:
                c = self.silhouette_candidates(obs, detections, templates[oid], frame)
                if c is not None:
                    cands.append(c)
        self.last_candidates = cands
        from .interpret import interpret_scene

        return interpret_scene(cands, templates, frame, self.config, self.confidence)


@register_pose_estimator(
    "scene",
    config=ScenePoseConfig,
    summary="PPF + template-ICP hypotheses, render-based verification, calibrated "
    "confidence, scene interpretation (no weights)",
)
def _build(context: StageContext, variant: str | None, config: ScenePoseConfig) -> ScenePoseEstimator:
    return ScenePoseEstimator(config, device=context.device, renderer_provider=context.renderer)
