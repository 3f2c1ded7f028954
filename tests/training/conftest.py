"""Fixtures of the training tests: the session's tiny dataset and tiny trained detectors."""
from __future__ import annotations

import pytest

from .fixtures import tiny_dataset, trained_model


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session", params=["maskrcnn", "retinamask"])
def trained(request, tmp_path_factory):
    """(detector name, model folder) for each detector."""
    return request.param, trained_model(tmp_path_factory.getbasetemp(), request.param)
