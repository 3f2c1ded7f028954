"""Tiny synthetic datasets, generated once per test session (160 x 120 pixels, a few images)."""
from __future__ import annotations

import pytest

from posekit.synth import PROFILES, SplitSize, generate

TINY = {"train_pbr": SplitSize(1, 1), "test": SplitSize(1, 2)}
TINY_SEED = 7
TINY_SIZE = (160, 120)


@pytest.fixture(scope="session")
def tiny_datasets(tmp_path_factory):
    """Profile name -> root of its tiny dataset (built lazily, one profile at a time)."""
    root = tmp_path_factory.mktemp("synth")
    built = {}

    def get(profile: str):
        if profile not in built:
            built[profile] = generate(profile, root / profile, TINY_SEED, sizes=TINY, width=TINY_SIZE[0],
                                      height=TINY_SIZE[1], progress=False).root
        return built[profile]

    return get


@pytest.fixture(params=sorted(PROFILES))
def profile_name(request) -> str:
    return request.param
