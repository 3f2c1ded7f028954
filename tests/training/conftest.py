"""Fixtures of the training tests: tiny trained detectors (the tiny dataset, ``tiny_root``, is tests/conftest.py's)."""
from __future__ import annotations

import pytest

from .fixtures import trained_model


@pytest.fixture(scope="session", params=["maskrcnn", "retinamask"])
def trained(request, tmp_path_factory):
    """(detector name, model folder) for each detector."""
    return request.param, trained_model(tmp_path_factory.getbasetemp(), request.param)
