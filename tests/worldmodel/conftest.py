"""Shared fixtures of the world-model tests."""

import pytest

from services.worldmodel import toy


@pytest.fixture(scope="module")
def toy_dir(tmp_path_factory):
    """Toy episodes (attached mode: particles follow the tool) in the simulator's dataset format."""
    return toy.write_dataset(tmp_path_factory.mktemp("toy"), episodes=10, frames=16, mode="attached",
                             per_side=3, tool_points=6)
