"""Every test here is marked ``reliability`` (a quick local run skips them with
``-m "not reliability"``; CI runs them, bounded): faults against the real ``companion run``."""
import pytest


def pytest_collection_modifyitems(items):
    for item in items:
        if "tests/reliability/" in str(item.fspath).replace("\\", "/"):
            item.add_marker(pytest.mark.reliability)
