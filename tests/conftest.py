"""Shared fixtures: a tiny rendered RGB-D scene with ground truth, built once per test session."""

import os
from pathlib import Path

import pytest
import torch

# SAM6D_TEST_THREADS=1 checks the suite on one thread (float results differ in the last bits)
torch.set_num_threads(int(os.environ.get("SAM6D_TEST_THREADS", "2")))

DATA = Path(__file__).resolve().parent / "data"  # golden vectors, key lists, poses (data/README.md)


@pytest.fixture(scope="session")
def renderer():
    from sam6d.render import make_renderer

    return make_renderer("auto")


@pytest.fixture(scope="session")
def tiny_scene(renderer):
    """One 320x240 image: toolbox + bracket + one distractor on a table; (objects, image)."""
    from sam6d.data import procedural
    from sam6d.data.demo_scene import DemoSceneConfig, make_demo_images

    cfg = DemoSceneConfig(
        n_images=1, width=320, height=240, fx=286.2, fy=286.8, instances=(1, 3), n_distractors=1, seed=3
    )
    objects, images = make_demo_images(cfg, renderer=renderer, objects=[procedural.toolbox(1), procedural.bracket(3)])
    return objects, images[0]


@pytest.fixture(scope="session")
def builtin_model():
    from sam6d import SAM6D

    return SAM6D.from_preset("builtin")


@pytest.fixture(scope="session")
def tiny_templates(builtin_model, tiny_scene):
    objects, _ = tiny_scene
    return [builtin_model.onboard(o) for o in objects]


def _vector_file(name: str):
    path = DATA / "vectors" / name
    if not path.exists():  # the vectors are part of the repository: a missing file is a failure
        pytest.fail(f"golden vectors not found at {path}; they are tracked in git under tests/data/vectors")
    return torch.load(path, weights_only=True)


@pytest.fixture(scope="session")
def pem_small():
    """The official small-config PEM: config, state_dict, inputs and every stage's output (vectors README §2)."""
    return _vector_file("pem_small.pt")


@pytest.fixture(scope="session")
def pem_ops():
    """Official FPS / ball query / weighted Procrustes / pairwise_distance cases (vectors README §3)."""
    return _vector_file("pem_ops.pt")


@pytest.fixture(scope="session")
def pem_small_net(pem_small):
    """The official small-config PEM with the golden random weights of pem_small.pt, in eval mode."""
    from sam6d.pose.pem.model import PemConfig, build_pem

    net = build_pem(PemConfig.from_official(pem_small["config"]))
    net.load_state_dict(pem_small["state_dict"], strict=True)
    return net.eval()


@pytest.fixture
def fail_write_at(monkeypatch):
    """``fail_write_at(k, exc, also=())``: the k-th (0-based) atomic file write raises ``exc``;
    ``also`` lists modules that imported ``atomic_write_bytes`` by name (their writes count too)."""
    from sam6d.io import atomic

    def arm(k: int, exc: BaseException, also=()):
        calls, real = {"n": 0}, atomic.atomic_write_bytes

        def writer(path, data):
            if calls["n"] == k:
                raise exc
            calls["n"] += 1
            return real(path, data)

        for module in (atomic, *also):
            monkeypatch.setattr(module, "atomic_write_bytes", writer)

    return arm
