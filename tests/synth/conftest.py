"""Fixtures of the synth tests (the tiny datasets themselves, ``tiny_datasets``, are tests/conftest.py's)."""
from __future__ import annotations

import pytest

from posekit.synth import PROFILES


@pytest.fixture(params=sorted(PROFILES))
def profile_name(request) -> str:
    return request.param
