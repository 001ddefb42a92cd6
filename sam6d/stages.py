"""Stage contracts and the backend registries.

Every stage of the pipeline is a backend registered under a name (plus optional variants) by a
decorator in its own file::

    @register_segmenter("sam", variants=("vit-h", "vit-l", "vit-b"), config=SamSegmenterConfig,
                        summary="SAM automatic masks (official settings)", requires="sam6d[sam]")
    def _build(context: StageContext, variant: str | None, config: SamSegmenterConfig) -> SamSegmenter:
        return SamSegmenter(replace(config, model_type=variant, device=context.device))

The factory receives the same :class:`StageContext` (device, precision, weights folder, the shared
renderer) for every stage, the chosen variant, and the backend's config with the user's options
applied (``--set segmenter.points_per_side=16``). Built-in backends are found by importing the
modules of the stage packages that register one; other packages register through the
``sam6d.backends`` entry-point group (a module imported on first use) or ``--plugin MODULE``.

The CLI choices and help, the error for an unknown name and the README backend table all come
from these registries (``sam6d backends`` prints the table).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from .errors import InputError

__all__ = [
    "StageContext",
    "StageSpec",
    "Segmenter",
    "Descriptor",
    "PoseEstimator",
    "Refiner",
    "Backend",
    "Registry",
    "SEGMENTERS",
    "DESCRIPTORS",
    "POSE_ESTIMATORS",
    "REFINERS",
    "REGISTRIES",
    "register_segmenter",
    "register_descriptor",
    "register_pose_estimator",
    "register_refiner",
    "apply_options",
    "backend_table",
    "load_plugin",
    "default_cache_key",
]


# ------------------------------------------------------------------------------------ contracts
@dataclass(frozen=True)
class StageContext:
    """What every stage factory receives: torch device, network precision (float32 | bfloat16 |
    float16 | auto), the checkpoint folder (None = $SAM6D_WEIGHTS or ~/.cache/sam6d/weights) and a
    callable returning the pipeline's one renderer (one GL context for onboarding and verification)."""

    device: str = "cpu"
    precision: str = "float32"
    weights_dir: str | None = None
    renderer: Callable[[], Any] | None = field(default=None, compare=False, repr=False)


def default_cache_key(stage: Any) -> str:
    """ "name:repr(config)": the cache key of a stage that defines none (also for objects that do not
    subclass the protocols)."""
    return f"{stage.name}:{getattr(stage, 'config', None)!r}"


class _Stage(Protocol):
    name: str

    @property
    def cache_key(self) -> str:
        """Text that changes whenever the stage's part of the onboarded templates would change."""
        return default_cache_key(self)


@runtime_checkable
class Segmenter(_Stage, Protocol):
    """Observation -> Proposals (binary full-size masks, xyxy boxes, confidences)."""

    def __call__(self, observation): ...


@runtime_checkable
class Descriptor(_Stage, Protocol):
    """Masked crops (n, 3, S, S) float in [0, 1] and crop masks (n, S, S) -> Descriptors
    (global (n, D), patches (n, P, C), patch validity (n, P)); the same call for queries and templates."""

    def __call__(self, crops, masks): ...


@runtime_checkable
class PoseEstimator(_Stage, Protocol):
    """(Observation, Detections, {object_id: ObjectTemplates}) -> PoseEstimates whose
    ``detection_index`` indexes the given detections.

    ``interprets_scene``: the stage takes every scored detection as evidence and returns the accepted
    instances itself (confidence = a calibrated probability); otherwise the pipeline selects instance
    groups first (``sam6d.matching.selection``) and calls ``select_best`` within each group.
    """

    interprets_scene: ClassVar[bool] = False

    def __call__(self, observation, detections, templates): ...

    def prepare(self, templates) -> None:
        """Object-side work once at onboarding, stored in ``templates.extras`` (then cached)."""
        return None

    def select_best(self, observation, poses, mask: np.ndarray, templates) -> int:
        """Index of the pose (of one group's candidates) that best explains ``mask`` (H, W) bool."""
        return int(np.argmax(poses.scores))


@runtime_checkable
class Refiner(_Stage, Protocol):
    """(Observation, PoseEstimates, {object_id: ObjectTemplates}) -> refined PoseEstimates (same order)."""

    def __call__(self, observation, poses, templates): ...


# ------------------------------------------------------------------------------------ stage specs
@dataclass(frozen=True)
class StageSpec:
    """One stage of a PipelineConfig: a registered backend name ("sam-vit-b") and its options, as
    (dotted config field, value) pairs (``(("iterations", 20),)``; nested: ``"ppf.voxel"``)."""

    name: str
    options: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def of(cls, value: StageSpec | str | dict) -> StageSpec:
        """A spec from a name, a {"name": ..., option: value} mapping, or a spec."""
        if isinstance(value, StageSpec):
            return value
        if isinstance(value, str):
            return cls(value)
        if isinstance(value, dict) and isinstance(value.get("name"), str):
            opts = {k: v for k, v in value.items() if k != "name"}
            opts.update(opts.pop("options", {}) or {})
            return cls(value["name"]).with_options(**opts)
        raise InputError(f"a stage is a backend name or {{'name': ..., option: value}}, got {value!r}")

    def with_options(self, **options: Any) -> StageSpec:
        merged = dict(self.options)
        merged.update(options)
        return StageSpec(self.name, tuple(sorted(merged.items())))

    def __str__(self) -> str:
        return self.name + "".join(f" {k}={v!r}" for k, v in self.options)


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def _coerce(value: Any, current: Any, where: str) -> Any:
    """``value`` (maybe a string from the command line) as the type of the field's current value."""
    if isinstance(value, str) and not isinstance(current, str):
        value = _parse_value(value)
    if current is None or value is None:
        return value
    if isinstance(current, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(current, (int, float)) and isinstance(value, (int, float)) and not isinstance(value, bool):
        if isinstance(current, float) or float(value).is_integer():
            return type(current)(value)
    elif isinstance(current, tuple) and isinstance(value, (list, tuple)):
        return tuple(value)
    elif isinstance(current, str) and isinstance(value, str):
        return value
    elif dataclasses.is_dataclass(current) and isinstance(value, dict):
        return apply_options(current, value, where)
    raise InputError(f"{where} must be a {type(current).__name__} like {current!r}, got {value!r}")


def apply_options(config: Any, options: dict[str, Any] | tuple, where: str = "option") -> Any:
    """A copy of the frozen dataclass ``config`` with dotted options applied (values coerced to the
    fields' types); InputError naming the valid fields for an unknown one."""
    items = options.items() if isinstance(options, dict) else options
    for key, value in items:
        head, _, rest = key.partition(".")
        names = [f.name for f in dataclasses.fields(config)]
        if head not in names:
            raise InputError(f"unknown {where} '{key}' for {type(config).__name__}; valid: {', '.join(names)}")
        current = getattr(config, head)
        if rest:
            if not dataclasses.is_dataclass(current):
                raise InputError(f"{where} '{key}': {head} is a {type(current).__name__}, not a group of settings")
            new = apply_options(current, {rest: value}, where)
        else:
            new = _coerce(value, current, f"{where} '{key}'")
        config = dataclasses.replace(config, **{head: new})
    return config


# ------------------------------------------------------------------------------------ registries
@dataclass(frozen=True)
class Backend:
    """A registered backend: ``build(context, variant, config)`` makes the stage."""

    kind: str
    name: str
    build: Callable[[StageContext, str | None, Any], Any]
    variants: tuple[str, ...] = ()
    default_variant: str | None = None
    config: type | None = None
    summary: str = ""
    requires: str = ""

    def accepted_names(self) -> list[str]:
        return [self.name] + [f"{self.name}-{v}" for v in self.variants]


class Registry:
    """The backends of one stage kind, filled by ``register`` decorators in the stage packages."""

    def __init__(self, kind: str, packages: tuple[str, ...]):
        self.kind = kind
        self.packages = packages
        self._backends: dict[str, Backend] = {}
        self._loaded = False

    def register(
        self,
        name: str,
        *,
        variants: tuple[str, ...] = (),
        default: str | None = None,
        config: type | None = None,
        summary: str = "",
        requires: str = "",
    ):
        """Decorator of a factory ``(context, variant, config) -> stage``; ``default`` is the variant
        the bare name means (default: the first variant)."""
        if default is None and variants:
            default = variants[0]

        def decorate(factory):
            if name in self._backends and self._backends[name].build is not factory:
                raise ValueError(f"{self.kind} '{name}' is registered twice")
            self._backends[name] = Backend(
                self.kind, name, factory, tuple(variants), default, config, summary, requires
            )
            return factory

        return decorate

    def _load(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for package in self.packages:
            pkg = importlib.import_module(package)
            for info in pkgutil.iter_modules(pkg.__path__, package + "."):
                path = Path(pkg.__path__[0]) / (info.name.rsplit(".", 1)[-1] + ".py")
                # only modules that register a backend: the others may need optional packages
                if path.exists() and "@register_" in path.read_text(encoding="utf-8"):
                    importlib.import_module(info.name)
        _load_entry_points()

    def backends(self) -> list[Backend]:
        """Weight-free backends first, then the others, each group by name (independent of import order)."""
        self._load()
        return sorted(self._backends.values(), key=lambda b: (b.requires != "", b.name))

    def names(self) -> list[str]:
        """Every accepted name: each backend and each of its ``name-variant`` forms."""
        return [n for b in self.backends() for n in b.accepted_names()]

    def describe(self) -> str:
        """One line for help and errors: 'builtin, sam (= sam-vit-h), sam-vit-l, sam-vit-b, ...'."""
        parts = []
        for b in self.backends():
            parts.append(f"{b.name} (= {b.name}-{b.default_variant})" if b.default_variant else b.name)
            parts += [f"{b.name}-{v}" for v in b.variants if v != b.default_variant]
        return ", ".join(parts)

    def resolve(self, name: str) -> tuple[Backend, str | None]:
        """The backend and variant a name means; InputError listing the available names."""
        self._load()
        if name in self._backends:
            b = self._backends[name]
            return b, b.default_variant
        for b in self.backends():
            if name.startswith(b.name + "-") and name[len(b.name) + 1 :] in b.variants:
                return b, name[len(b.name) + 1 :]
        raise InputError(f"unknown {self.kind} '{name}'; available: {self.describe()}")

    def build(self, spec: StageSpec | str, context: StageContext = StageContext()):
        spec = StageSpec.of(spec)
        backend, variant = self.resolve(spec.name)
        if backend.config is None:
            if spec.options:
                raise InputError(f"{self.kind} '{spec.name}' takes no options, got {dict(spec.options)}")
            config = None
        else:
            config = apply_options(backend.config(), spec.options, f"{self.kind} option")
        return backend.build(context, variant, config)


SEGMENTERS = Registry("segmenter", ("sam6d.segmentation",))
DESCRIPTORS = Registry("descriptor", ("sam6d.description",))
POSE_ESTIMATORS = Registry("pose estimator", ("sam6d.pose", "sam6d.pose.pem"))
REFINERS = Registry("refiner", ("sam6d.pose",))
REGISTRIES = {"segmenter": SEGMENTERS, "descriptor": DESCRIPTORS, "pose": POSE_ESTIMATORS, "refiner": REFINERS}

register_segmenter = SEGMENTERS.register
register_descriptor = DESCRIPTORS.register
register_pose_estimator = POSE_ESTIMATORS.register
register_refiner = REFINERS.register

_ENTRY_POINTS_LOADED = False


def _load_entry_points() -> None:
    """Import the modules other packages list under the ``sam6d.backends`` entry-point group."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    from importlib.metadata import entry_points

    for ep in entry_points(group="sam6d.backends"):
        ep.load()


def load_plugin(module: str) -> None:
    """Import a module that registers backends (``--plugin``); InputError if it cannot be imported."""
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise InputError(
            f"cannot import plugin module '{module}' ({exc}); put it on PYTHONPATH or install its package"
        ) from exc


def backend_table() -> str:
    """The Markdown table of every registered backend (the README's, printed by ``sam6d backends``)."""
    rows = ["| stage | name | variants | needs | what it is |", "|---|---|---|---|---|"]
    for kind, reg in REGISTRIES.items():
        for b in reg.backends():
            variants = ", ".join(f"`{v}`" + (" (default)" if v == b.default_variant else "") for v in b.variants)
            rows.append(f"| {kind} | `{b.name}` | {variants or '-'} | {b.requires or '-'} | {b.summary} |")
    return "\n".join(rows)
