"""Fixtures shared by the benchmarks."""
import pytest


@pytest.fixture(scope="module")
def private_cache(tmp_path_factory):
    """``POSEKIT_CACHE`` in a fresh folder for one benchmark module: nothing is read from an earlier run's cache."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("POSEKIT_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield
