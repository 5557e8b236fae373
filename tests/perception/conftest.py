"""Synthetic scenes with known answers, rendered once per test session."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.config import PerceptionConfig
from tests.conftest import REPO  # noqa: F401 (re-exported for tests)
from services.perception.synthetic import Box, SyntheticCamera, render_stereo

BLUE_BOX = Box(0, (0.0, 0.0, 0.03), (0.08, 0.06, 0.06), (40, 60, 200))
RED_CLOTH = Box(1, (0.12, 0.05, 0.004), (0.15, 0.12, 0.008), (200, 40, 40))
GREEN_ROPE = Box(2, (-0.12, 0.06, 0.008), (0.02, 0.18, 0.016), (40, 170, 60))

OBJECTS = [
    dict(id=0, name="box", material=1, budget=150, hsv=[[100, 100, 30, 130, 255, 255]]),
    dict(id=1, name="cloth", material=4, budget=150, hsv=[[172, 100, 30, 8, 255, 255]]),
    dict(id=2, name="rope", material=3, budget=100, hsv=[[45, 100, 30, 75, 255, 255]]),
]


@pytest.fixture(scope="session")
def scene_camera() -> SyntheticCamera:
    """A ZED-like camera at 640x360 (f ~ 350 px, 0.12 m baseline) 0.9 m from the table centre."""
    return SyntheticCamera.look_at([0.0, -0.65, 0.65], [0.0, 0.0, 0.0], size=(640, 360))


@pytest.fixture(scope="session")
def scene(scene_camera):
    """Box, cloth and rope on a textured table."""
    return render_stereo(scene_camera, (BLUE_BOX, RED_CLOTH, GREEN_ROPE), seed=3)


@pytest.fixture(scope="session")
def plane():
    """The bare table seen straight down from 0.8 m: every pixel at depth 0.8."""
    cam = SyntheticCamera.look_at([0.0, 0.0, 0.8], [0.0, 0.001, 0.0], size=(320, 180), hfov_deg=60)
    return render_stereo(cam, (), seed=5)


@pytest.fixture
def config() -> PerceptionConfig:
    return PerceptionConfig(objects=OBJECTS)


def colour_patch_image(h: int = 40, w: int = 60) -> np.ndarray:
    """Left half pure red, right half pure green (RGB)."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (220, 30, 30)
    img[:, w // 2:] = (30, 200, 30)
    return img
