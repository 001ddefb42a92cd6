"""FastSAM segmenter: checkpoints in the official layout (random weights), letterbox-correct masks, no network."""

import importlib.util
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

# ultralytics writes its settings file on import: keep it out of the user's config directory
os.environ.setdefault("YOLO_CONFIG_DIR", str(Path(tempfile.gettempdir()) / "sam6d-tests-ultralytics"))

from sam6d.errors import InputError  # noqa: E402
from sam6d.segmentation.fastsam import FastSamConfig, FastSamSegmenter, _import_ultralytics, unletterbox_masks  # noqa: E402
from sam6d.testing import write_random_checkpoint  # noqa: E402
from sam6d.types import Observation, Proposals  # noqa: E402
from sam6d.weights import WeightsMissing  # noqa: E402

KEYS = Path(__file__).resolve().parent / "data" / "keys" / "fastsam_x_keys.tsv"
HAVE_ULTRALYTICS = importlib.util.find_spec("ultralytics") is not None
# never import ultralytics directly here: sam6d's import sets YOLO_OFFLINE first (no_network checks it)
needs_ultralytics = pytest.mark.skipif(not HAVE_ULTRALYTICS, reason="needs sam6d[fastsam] (ultralytics)")


@pytest.fixture(scope="module", autouse=True)
def no_network():
    """Any connection or DNS lookup during these tests is an error."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args[:2]}")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(socket.socket, "connect", refuse)
        mp.setattr(socket, "create_connection", refuse)
        mp.setattr(socket, "getaddrinfo", refuse)
        yield


def _build(size: str, folder: Path):
    """An untrained YOLOv8{size}-seg with one class (FastSAM's layout), from ultralytics' bundled yaml."""
    import yaml

    ultralytics = _import_ultralytics()
    from ultralytics.nn.tasks import yaml_model_load

    d = yaml_model_load(f"yolov8{size}-seg.yaml")
    cfg = {k: d[k] for k in ("scales", "backbone", "head")}
    cfg["nc"] = 1
    path = folder / f"yolov8{size}-seg.yaml"  # ultralytics reads the scale from the file name
    path.write_text(yaml.safe_dump(cfg))
    return ultralytics.YOLO(str(path))


@pytest.fixture(scope="module")
def fastsam_s(tmp_path_factory):
    """FastSAM-s.pt written with ultralytics' own checkpoint saver; (path, state_dict written)."""
    if not HAVE_ULTRALYTICS:
        pytest.skip("needs sam6d[fastsam] (ultralytics)")
    path = tmp_path_factory.mktemp("fastsam") / "FastSAM-s.pt"
    written = write_random_checkpoint(path, "FastSAM-s")  # YOLO.save: {"model": fp16 module, "date", ...}
    return path, written


@pytest.fixture(scope="module")
def segmenter(fastsam_s):
    return FastSamSegmenter(_cfg(fastsam_s))


def _cfg(fastsam_s, **kw) -> FastSamConfig:
    """FastSAM-s at imgsz 320, at most 60 proposals (keeps the tests fast)."""
    return FastSamConfig(**{"model": "FastSAM-s", "weights": str(fastsam_s[0]), "imgsz": 320, "max_det": 60, **kw})


def _scene(h=480, w=640) -> Observation:
    rgb = np.full((h, w, 3), 90, np.uint8)
    cv2.rectangle(rgb, (60, 80), (220, 300), (230, 40, 40), -1)
    cv2.circle(rgb, (420, 250), 90, (40, 200, 60), -1)
    cv2.rectangle(rgb, (300, 380), (620, 470), (250, 250, 250), -1)
    K = np.array([[500.0, 0, w / 2], [0, 500.0, h / 2], [0, 0, 1]])
    return Observation(rgb, np.ones((h, w), np.float32), K)


def _inside_box(masks: np.ndarray, boxes: np.ndarray, tol: float = 2.0) -> np.ndarray:
    """Per mask: fraction of its pixels (centres at integer + 0.5 in box coordinates) inside its box +- tol
    (ultralytics crops masks to the box at input resolution: one input pixel is 2 image pixels at gain 0.5)."""
    out = []
    for m, (x1, y1, x2, y2) in zip(masks, boxes):
        ys, xs = np.nonzero(m)
        xs, ys = xs + 0.5, ys + 0.5
        out.append(((xs > x1 - tol) & (xs < x2 + tol) & (ys > y1 - tol) & (ys < y2 + tol)).mean())
    return np.array(out)


def _centroids(masks: np.ndarray) -> np.ndarray:
    """(N, 2) mean (x, y) of each mask's pixels."""
    ys, xs = np.mgrid[: masks.shape[1], : masks.shape[2]]
    n = np.maximum(masks.sum((1, 2)), 1)
    return np.stack([(masks * xs).sum((1, 2)) / n, (masks * ys).sum((1, 2)) / n], 1)


# ------------------------------------------------------------------------------------------ layout
@pytest.mark.slow
@needs_ultralytics
def test_fastsam_x_layout_matches_official_keys(tmp_path):
    """yolov8x-seg with one class has exactly FastSAM-x.pt's 657 tensors (names and shapes)."""
    ref = dict(line.split("\t") for line in KEYS.read_text().splitlines() if line.strip())
    sd = _build("x", tmp_path).model.state_dict()
    assert len(ref) == len(sd) == 657
    assert {k: str(tuple(v.shape)) for k, v in sd.items()} == ref
    assert sum(v.numel() for v in sd.values()) == 71_812_301


def test_fastsam_s_layout_and_strict_load(fastsam_s, segmenter):
    """FastSAM-s (YOLOv8s-seg, one class): its keys are a subset of FastSAM-x's (fewer C2f bottlenecks,
    narrower layers) with the same head outputs; the segmenter holds exactly the tensors written."""
    path, written = fastsam_s
    ref = dict(line.split("\t") for line in KEYS.read_text().splitlines() if line.strip())
    assert set(written) < set(ref) and len(written) == 417
    assert all(len(eval(ref[k])) == v.ndim for k, v in written.items())
    shapes = {k: tuple(v.shape) for k, v in written.items()}
    assert shapes["model.0.conv.weight"] == (32, 3, 3, 3)
    assert shapes["model.22.dfl.conv.weight"] == (1, 16, 1, 1)
    for i in range(3):  # box (4 x 16 DFL bins), one class, 32 mask coefficients
        assert shapes[f"model.22.cv2.{i}.2.weight"][0] == 64
        assert shapes[f"model.22.cv3.{i}.2.weight"][0] == 1
        assert shapes[f"model.22.cv4.{i}.2.weight"][0] == 32
    assert shapes["model.22.proto.cv3.conv.weight"][0] == 32
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    assert isinstance(ckpt, dict) and isinstance(ckpt["model"], torch.nn.Module)
    assert next(ckpt["model"].parameters()).dtype == torch.float16  # as ultralytics ships checkpoints
    stored = ckpt["model"].state_dict()
    assert set(stored) == set(written)
    for k, v in written.items():
        assert torch.equal(stored[k], v), k
    # the segmenter loads that module (and fuses Conv+BN when it sets up the predictor)
    assert segmenter.weights == path and segmenter.model.model.model[0].conv.weight.dtype == torch.float32


def test_thread_settings_survive(segmenter):
    """ultralytics' process-wide thread settings (torch, OpenCV, OMP_NUM_THREADS) are undone."""
    n_torch, n_cv, omp = torch.get_num_threads(), cv2.getNumThreads(), os.environ.get("OMP_NUM_THREADS")
    FastSamSegmenter(segmenter.config)(_scene(240, 320))
    assert (torch.get_num_threads(), cv2.getNumThreads(), os.environ.get("OMP_NUM_THREADS")) == (n_torch, n_cv, omp)


# ------------------------------------------------------------------------------------------ forward
def test_proposals_on_non_square_image(segmenter):
    """640x480 at imgsz 320: the network input is 320x256 (8 padded rows at top and bottom)."""
    obs = _scene()
    p = segmenter(obs)
    assert isinstance(p, Proposals) and len(p) > 5
    assert p.masks.dtype == bool and p.masks.shape == (len(p), 480, 640)
    assert p.boxes.dtype == np.float32 and p.boxes.shape == (len(p), 4)
    assert p.scores.dtype == np.float32 and p.scores.shape == (len(p),)
    assert np.all((p.scores >= 0.05) & (p.scores <= 1)) and np.all(np.diff(p.scores) <= 1e-6)
    b = p.boxes
    assert np.all(b[:, 0] >= 0) and np.all(b[:, 1] >= 0) and np.all(b[:, 2] <= 640) and np.all(b[:, 3] <= 480)
    assert np.all(b[:, 2] > b[:, 0]) and np.all(b[:, 3] > b[:, 1])
    assert p.masks.any((1, 2)).all()
    # masks lie on their boxes (ultralytics crops each mask to its box at input resolution)
    assert _inside_box(p.masks, b).min() > 0.99


def test_masks_aligned_like_ultralytics_retina_masks(fastsam_s, segmenter):
    """Low-resolution masks cut out of the letterbox agree with ultralytics' full-resolution masks;
    the official resize of the padded mask does not."""
    obs = _scene()
    ours = segmenter(obs)
    raw = segmenter.predict(obs.rgb)
    retina = FastSamSegmenter(_cfg(fastsam_s, retina_masks=True))(obs)
    # same detections (a mask empty at one resolution may have a pixel at the other: match by box)
    match = [int(np.flatnonzero(np.abs(retina.boxes - b).max(1) < 1e-3)[0]) for b in ours.boxes]
    assert len(match) >= 0.9 * len(retina)
    retina = retina.select(match)
    # random prototypes are noisy, so the two resolutions differ in detail: compare where masks lie
    c_ret, c_ours = _centroids(retina.masks), _centroids(ours.masks)
    err = np.abs(c_ours - c_ret).max(1)
    assert np.median(err) < 1.0 and err.max() < 3.0
    # the official code: F.interpolate of the padded (256, 320) masks straight to (480, 640)
    assert raw.masks.data.shape[-2:] == (256, 320)
    official = (
        torch.nn.functional.interpolate(
            raw.masks.data[:, None].float(), size=(480, 640), mode="bilinear", align_corners=False
        )[:, 0].numpy()
        > 0.5
    )
    raw_boxes = raw.boxes.xyxy.numpy()
    official = official[[int(np.flatnonzero(np.abs(raw_boxes - b).max(1) < 1e-3)[0]) for b in ours.boxes]]
    err_off = np.abs(_centroids(official) - c_ret).max(1)
    assert np.median(err_off) > 2.0 + np.median(err)
    assert _inside_box(official, retina.boxes).min() < 0.97


@needs_ultralytics
def test_unletterbox_inverts_ultralytics_letterbox():
    """A mask letterboxed by ultralytics' own LetterBox comes back onto the original pixels."""
    _import_ultralytics()
    from ultralytics.data.augment import LetterBox

    for (h, w), imgsz in (((480, 640), 320), ((360, 640), 640), ((500, 375), 320), ((480, 640), 640)):
        full = np.zeros((h, w), np.uint8)
        cv2.ellipse(full, (w // 3, h // 2), (w // 6, h // 4), 20, 0, 360, 255, -1)
        cv2.rectangle(full, (int(0.6 * w), int(0.7 * h)), (w - 1, h - 1), 255, -1)  # touches the corner
        lb = LetterBox((imgsz, imgsz), auto=True, stride=32)(image=np.repeat(full[..., None], 3, 2))[..., 0]
        assert max(lb.shape) == imgsz and lb.shape[0] % 32 == 0 and lb.shape[1] % 32 == 0
        back = unletterbox_masks(torch.from_numpy(lb > 127)[None], h, w)[0].numpy()
        assert back.shape == (h, w) and back.dtype == bool
        ref = full > 127
        assert (back & ref).sum() / (back | ref).sum() > 0.97, (h, w, imgsz)
    assert unletterbox_masks(torch.zeros((0, 256, 320)), 480, 640).shape == (0, 480, 640)


def test_conf_is_the_configured_value(fastsam_s, segmenter):
    """conf 0.05 (the configured value) keeps proposals that the official hard-coded 0.25 drops."""
    obs = _scene()
    low = segmenter(obs)
    high = FastSamSegmenter(_cfg(fastsam_s, conf=0.25))(obs)
    assert len(high) < len(low) and low.scores.min() < 0.25
    assert np.all(high.scores >= 0.25)
    assert FastSamConfig().conf == 0.05 and FastSamConfig().iou == 0.9 and FastSamConfig().max_det == 200
    assert FastSamConfig().imgsz == 640 and FastSamConfig().retina_masks is False


def test_nothing_found_is_empty(fastsam_s):
    seg = FastSamSegmenter(_cfg(fastsam_s, conf=0.99))
    p = seg(_scene(240, 320))
    assert len(p) == 0 and p.masks.shape == (0, 240, 320) and p.boxes.shape == (0, 4) and p.scores.shape == (0,)


def test_channel_order_and_bfloat16(fastsam_s, segmenter, monkeypatch):
    """ultralytics gets BGR (official: the RGB array); bf16 autocast runs on CPU."""
    obs = _scene(240, 320)
    seen = []
    real = segmenter.model.predict

    def spy(source, **kw):
        seen.append(source.copy())
        return real(source, **kw)

    monkeypatch.setattr(segmenter.model, "predict", spy)
    segmenter(obs)
    assert np.array_equal(seen[-1], obs.rgb[..., ::-1])
    bf = FastSamSegmenter(_cfg(fastsam_s, precision="bfloat16", official_channel_swap=True))
    monkeypatch.setattr(bf.model, "predict", spy)
    p = bf(obs)
    assert np.array_equal(seen[-1], obs.rgb)
    assert p.masks.shape[1:] == (240, 320) and p.masks.dtype == bool and np.all((p.scores >= 0) & (p.scores <= 1))


# ------------------------------------------------------------------------------------------ errors
def test_missing_weights_name_the_file(tmp_path):
    with pytest.raises(WeightsMissing, match="FastSAM-x.pt"):
        FastSamSegmenter(FastSamConfig(weights_dir=str(tmp_path)))
    with pytest.raises(WeightsMissing, match="FastSAM-s.pt"):
        FastSamSegmenter(FastSamConfig(model="FastSAM-s", weights_dir=str(tmp_path)))
    with pytest.raises(WeightsMissing, match="nothere.pt"):
        FastSamSegmenter(FastSamConfig(weights=str(tmp_path / "nothere.pt")))


def test_bad_config_and_bad_file(tmp_path):
    for kw in ({"model": "FastSAM-m"}, {"precision": "fp8"}, {"conf": 1.5}, {"imgsz": 16}, {"max_det": 0}):
        with pytest.raises(InputError):
            FastSamConfig(**kw)
    bad = tmp_path / "FastSAM-x.pt"
    bad.write_bytes(b"not a checkpoint")
    if HAVE_ULTRALYTICS:
        with pytest.raises(InputError, match="cannot load FastSAM checkpoint"):
            FastSamSegmenter(FastSamConfig(weights=str(bad)))


def test_missing_ultralytics_says_which_extra(tmp_path, monkeypatch):
    (tmp_path / "FastSAM-x.pt").write_bytes(b"x")
    monkeypatch.setitem(sys.modules, "ultralytics", None)  # import ultralytics -> ImportError
    with pytest.raises(InputError, match=r"pip install sam6d\[fastsam\]"):
        FastSamSegmenter(FastSamConfig(weights_dir=str(tmp_path)))


def test_lazy_import():
    code = (
        "import sys, sam6d, sam6d.segmentation.fastsam, sam6d.pipeline; "
        "assert 'ultralytics' not in sys.modules, 'ultralytics imported eagerly'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_unletterbox_at_the_image_size_only_thresholds():
    """Retina masks (already H x W): the same threshold as the resize path, for soft and binary masks."""
    g = torch.Generator().manual_seed(0)
    soft = torch.rand(3, 24, 32, generator=g)
    soft[0, :2] = 0.5
    assert torch.equal(unletterbox_masks(soft, 24, 32), soft >= 0.5)
    binary = (soft > 0.3).to(torch.uint8)  # ultralytics' masks are 0/1 uint8
    assert torch.equal(unletterbox_masks(binary, 24, 32), binary > 0.5)
    assert unletterbox_masks(binary[:0], 24, 32).shape == (0, 24, 32)
