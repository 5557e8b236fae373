"""Configuration of the perception pipeline: which objects to find and how.

A YAML (or the `perception` section of a scene file) looks like::

    objects:
      - {id: 0, name: box, material: 1, budget: 200, hsv: [[100, 80, 40, 130, 255, 255]]}
      - {id: 1, name: rope, material: 3, budget: 150, hsv: [[0, 120, 40, 8, 255, 255],
                                                             [172, 120, 40, 180, 255, 255]]}
    output_size: [640, 360]
    masks: hsv            # hsv | sim | onnx
    depth: sgbm           # sgbm | onnx
    sgbm: {num_disparities: 64, block_size: 3, min_disparity: 0}

HSV ranges use OpenCV's 8-bit convention (H 0..180, S and V 0..255): [h_lo, s_lo, v_lo, h_hi,
s_hi, v_hi]; several ranges per object are OR-ed (red wraps around H = 0).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from services.common.checks import at_least, positive

MATERIALS = {0: "end_effector", 1: "rigid", 2: "granular", 3: "rope", 4: "cloth"}


@dataclass(frozen=True)
class ObjectSpec:
    """One object the pipeline looks for.

    Attributes:
        id: object id on the wire (the simulator's id when its segmentation is used).
        name: human-readable name.
        material: material code (1 rigid, 2 granular, 3 rope, 4 cloth).
        budget: particles per frame after farthest-point sampling.
        hsv: colour ranges [h_lo, s_lo, v_lo, h_hi, s_hi, v_hi] for the HSV mask provider.
        onnx_class: class index of this object in an ONNX segmentation model's output.
        completion: "" (the visible surface as seen), "box" (fit a box resting on the support
            plane and sample all six faces; for rigid boxes) or "tube" (project onto the
            centreline; for ropes, whose particles the simulator tracks along the axis).
        surface_offset: metres to push points away from the camera (a grain's or the rope's
            radius: the simulator's particles are sphere and tube centres).
        open_px: radius of the morphological opening that cleans the HSV mask (0 for objects
            only a few pixels across, such as grains).
    """

    id: int
    name: str
    material: int
    budget: int = 200
    hsv: tuple[tuple[int, ...], ...] = ()
    onnx_class: int | None = None
    completion: str = ""
    surface_offset: float = 0.0
    open_px: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.open_px <= 10:
            raise ValueError(f"object {self.name!r} open_px must be in 0..10, got {self.open_px}")
        if self.completion not in ("", "box", "tube"):
            raise ValueError(f"object {self.name!r} completion must be '', 'box' or 'tube', got {self.completion!r}")
        if not 0 <= self.surface_offset < 0.1:
            raise ValueError(f"object {self.name!r} surface_offset must be in [0, 0.1) m, got {self.surface_offset}")
        if not 0 <= self.id < 65536:
            raise ValueError(f"object id must fit uint16, got {self.id}")
        if self.material not in MATERIALS or self.material == 0:
            raise ValueError(f"object {self.name!r} material must be one of 1..4, got {self.material}")
        if self.budget < 1:
            raise ValueError(f"object {self.name!r} budget must be >= 1, got {self.budget}")
        ranges = tuple(tuple(int(v) for v in r) for r in self.hsv)
        for r in ranges:
            if len(r) != 6 or not (0 <= r[0] <= 180 and 0 <= r[3] <= 180
                                   and all(0 <= v <= 255 for v in r[1:3] + r[4:6])):
                raise ValueError(f"object {self.name!r} hsv range must be [h_lo,s_lo,v_lo,h_hi,s_hi,v_hi] "
                                 f"with H in 0..180, S/V in 0..255, got {list(r)}")
        object.__setattr__(self, "hsv", ranges)


@dataclass(frozen=True)
class SgbmConfig:
    """OpenCV StereoSGBM parameters (3-way mode).

    Attributes:
        depth_range: (near, far) metres the objects can be at; when given, min_disparity is set
            from `far` once the camera's f * B is known, and num_disparities is raised (in
            steps of 16) until `near` is covered.
        lr_check: also match with the right image as reference and keep a left disparity only
            where the right one agrees within `lr_max_diff` px. This removes the band that
            SGBM fills with an occluder's disparity next to its left edge (where the right camera
            cannot see the object behind it; the tool next to a pushed box, measured 4 cm off).
    """

    num_disparities: int = 64
    block_size: int = 3
    min_disparity: int = 0
    depth_range: tuple[float, float] | None = None
    lr_check: bool = True
    lr_max_diff: float = 1.0
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    crop_margin: int = 8

    def __post_init__(self) -> None:
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(f"num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd and >= 1, got {self.block_size}")
        at_least(self, 0, "crop_margin")
        if self.depth_range is not None:
            near, far = (float(v) for v in self.depth_range)
            if not 0 < near < far:
                raise ValueError(f"depth_range must be (near, far) with 0 < near < far, got {self.depth_range}")
            object.__setattr__(self, "depth_range", (near, far))

    def for_camera(self, focal_baseline: float) -> SgbmConfig:
        """min/num disparities covering `depth_range` for a camera with this f * B (pixel-metres)."""
        if self.depth_range is None:
            return self
        near, far = self.depth_range
        lo = max(0, int(np.floor(focal_baseline / far)))
        span = max(16, int(np.ceil((focal_baseline / near - lo) / 16.0)) * 16)
        return replace(self, min_disparity=lo, num_disparities=span, depth_range=None)


@dataclass(frozen=True)
class FilterConfig:
    """Outlier removal and mask clean-up.

    Attributes:
        erode: pixels eroded from each mask before back-projection (edge pixels bleed depth).
        mad_k: keep depths within mad_k robust sigmas (1.4826 MAD) of the object's median.
        stat_neighbors, stat_std: statistical outlier removal (open3d) parameters; 0 disables.
        min_points: fewer valid points than this marks the object absent.
        max_depth: points farther than this (metres) are dropped as invalid.
        thin: an object's pixels are thinned by a fixed stride to at most thin * budget before
            the statistical filter and sampling (their cost grows with the count; FPS coverage
            barely changes).
    """

    erode: int = 1
    mad_k: float = 4.0
    stat_neighbors: int = 12
    stat_std: float = 2.5
    min_points: int = 20
    max_depth: float = 5.0
    thin: float = 4.0

    def __post_init__(self) -> None:
        at_least(self, 1, "thin", "min_points")
        at_least(self, 0, "erode", "stat_neighbors")
        positive(self, "mad_k", "stat_std", "max_depth")


@dataclass(frozen=True)
class PerceptionConfig:
    """Everything the pipeline needs besides the calibration.

    Attributes:
        objects: the objects to find, in priority order (an earlier object wins a pixel).
        output_size: (width, height) of the rectified images the pipeline works on.
        masks: mask provider: "hsv", "sim" (the frame's segmentation) or "onnx".
        depth: depth provider: "sgbm" or "onnx".
        onnx_masks, onnx_depth: model paths for the ONNX providers.
        onnx_input_size: (width, height) the ONNX models take.
        support_z: height of the table in `base` (box completion puts the bottom face there).
        tools: the end-effector tool per arm; their points come from each arm's RobotState.
    """

    objects: tuple[ObjectSpec, ...]
    output_size: tuple[int, int] = (640, 360)
    masks: str = "hsv"
    depth: str = "sgbm"
    sgbm: SgbmConfig = field(default_factory=SgbmConfig)
    filters: FilterConfig = field(default_factory=FilterConfig)
    onnx_masks: str | None = None
    onnx_depth: str | None = None
    onnx_input_size: tuple[int, int] = (640, 360)
    support_z: float = 0.0
    tools: tuple = ()  # services.perception.tools.ToolSpec per arm, in arm-index order

    def __post_init__(self) -> None:
        from services.perception.tools import ToolSpec

        tools = tuple(t if isinstance(t, ToolSpec) else ToolSpec(**t) for t in self.tools)
        object.__setattr__(self, "tools", tools)
        objects = tuple(o if isinstance(o, ObjectSpec) else ObjectSpec(**o) for o in self.objects)
        if not objects:
            raise ValueError("objects must list at least one object")
        ids = [o.id for o in objects]
        if len(set(ids)) != len(ids):
            raise ValueError(f"object ids must be unique, got {ids}")
        object.__setattr__(self, "objects", objects)
        for name in ("output_size", "onnx_input_size"):
            size = tuple(int(v) for v in getattr(self, name))
            if len(size) != 2 or min(size) <= 0:
                raise ValueError(f"{name} must be [width, height] > 0, got {getattr(self, name)}")
            object.__setattr__(self, name, size)
        if self.masks not in ("hsv", "sim", "onnx"):
            raise ValueError(f"masks must be hsv, sim or onnx, got {self.masks!r}")
        if self.depth not in ("sgbm", "onnx"):
            raise ValueError(f"depth must be sgbm or onnx, got {self.depth!r}")
        if self.masks == "hsv" and not all(o.hsv for o in objects):
            missing = [o.name for o in objects if not o.hsv]
            raise ValueError(f"masks 'hsv' needs hsv ranges for every object; missing for {missing}")
        if self.masks == "onnx" and (not self.onnx_masks or any(o.onnx_class is None for o in objects)):
            raise ValueError("masks 'onnx' needs onnx_masks (model path) and onnx_class for every object")
        if self.depth == "onnx" and not self.onnx_depth:
            raise ValueError("depth 'onnx' needs onnx_depth (model path)")
        if isinstance(self.sgbm, dict):
            object.__setattr__(self, "sgbm", SgbmConfig(**self.sgbm))
        if isinstance(self.filters, dict):
            object.__setattr__(self, "filters", FilterConfig(**self.filters))

    @property
    def total_budget(self) -> int:
        """P: particles in a frame when every object is present."""
        return sum(o.budget for o in self.objects)

    @classmethod
    def from_dict(cls, data: dict) -> PerceptionConfig:
        """Build from a parsed YAML mapping; unknown keys are an error."""
        try:
            return cls(**data)
        except TypeError as exc:
            raise ValueError(f"perception config: {exc}") from exc

    def to_dict(self) -> dict:
        """Plain mapping (YAML-ready)."""
        return asdict(self)


CONFIG_DIR = Path(__file__).with_name("configs")


def shipped_configs() -> list[str]:
    """Names of the configs shipped for the simulator's tasks (`configs/<task>.yaml`)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def load_config(path: str | Path) -> PerceptionConfig:
    """Read a perception config YAML (a top-level `perception:` key is accepted too).

    Args:
        path: a YAML file, or the name of a shipped config (a simulator task, e.g. "rope").
    """
    path = Path(path)
    if not path.exists() and path.suffix == "" and (CONFIG_DIR / f"{path.name}.yaml").is_file():
        path = CONFIG_DIR / f"{path.name}.yaml"
    if not path.is_file():
        raise ValueError(f"perception config {path} not found (shipped: {', '.join(shipped_configs())})")
    data = yaml.safe_load(path.read_text())
    if isinstance(data, dict) and "perception" in data:
        data = data["perception"]
    if not isinstance(data, dict):
        raise ValueError(f"{path}: perception config must be a mapping")
    return PerceptionConfig.from_dict(data)
