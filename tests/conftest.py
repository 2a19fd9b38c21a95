"""Fixtures shared by all test folders."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def bus_dir():
    """A private local-bus socket directory (short path: AF_UNIX limits) for every hub and node of the
    session, subprocesses included (they inherit HIL_BUS_DIR)."""
    d = tempfile.mkdtemp(prefix="hilbus")
    old = os.environ.get("HIL_BUS_DIR")
    os.environ["HIL_BUS_DIR"] = d
    yield Path(d)
    if old is None:
        os.environ.pop("HIL_BUS_DIR", None)
    else:
        os.environ["HIL_BUS_DIR"] = old
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="session", autouse=True)
def design_cache_dir(tmp_path_factory):
    """A fresh design cache per session: the first design of each config is computed (and so tested),
    later ones reuse it, and the user's own cache is never touched."""
    d = tmp_path_factory.mktemp("design-cache")
    old = os.environ.get("HIL_CACHE_DIR")
    os.environ["HIL_CACHE_DIR"] = str(d)
    yield d
    if old is None:
        os.environ.pop("HIL_CACHE_DIR", None)
    else:
        os.environ["HIL_CACHE_DIR"] = old
