"""Fixtures for the transport tests: a private local-bus directory, unique channels, hubs, node processes."""

from __future__ import annotations

import itertools
import os

import pytest
from transport_testlib import BUSNODE, LineReader, Nodes  # noqa: F401 - re-exported for the fixtures

from hil.transports.localbus import HubProcess

_names = itertools.count()


@pytest.fixture(scope="session", autouse=True)
def _private_bus_dir(bus_dir):
    """Every hub and node of these tests uses the session's private socket directory (tests/conftest.py)."""
    return bus_dir


@pytest.fixture
def channel() -> str:
    return f"t{os.getpid()}-{next(_names)}"


@pytest.fixture
def hub(channel):
    h = HubProcess(channel).start()
    yield h
    h.stop()


@pytest.fixture
def nodes():
    n = Nodes()
    yield n
    n.kill()
