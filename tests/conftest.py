"""Markers (pyproject.toml): ``fem`` builds meshes and assembles forms,
``mpi`` launches mpirun, ``slow`` takes more than a few seconds. Every
``fem`` or ``mpi`` test counts as slow, so ``./test.sh -m "not slow"`` is
the algebraic, config and architecture suite that runs in seconds."""
import pytest


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("fem") or item.get_closest_marker("mpi"):
            item.add_marker(pytest.mark.slow)
