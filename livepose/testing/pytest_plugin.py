"""pytest plugin for method authors: ``pytest_plugins = ["livepose.testing.pytest_plugin"]`` in a conftest.

Gives the fixture ``check_livepose_method``: :func:`livepose.testing.check_method` itself, so
``def test_conforms(check_livepose_method): check_livepose_method("mymethod")``.
"""

from __future__ import annotations

import pytest

from livepose.testing import check_method


@pytest.fixture
def check_livepose_method():
    """:func:`livepose.testing.check_method` (fails the test with a message naming the broken check)."""
    return check_method
