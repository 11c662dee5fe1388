"""Puts the repository root on sys.path so tests import `core` the way the add-on does."""
import os
import socket
import sys

import pytest

# Idle OpenMP threads spin by default and starve the working ones on a 2-core machine
# (2-thread renders measured 20-60x slower); set it before anything imports torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture
def no_network(monkeypatch):
    """Any attempt to open a connection fails the test loudly."""
    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args!r}")
    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


_EXIT_STATUS = [0]


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS[0] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """After the report: leave without bpy's C++ teardown, which can hang for ever
    (see dev/bpy_exit.py)."""
    if "bpy" in sys.modules:
        from dev.bpy_exit import leave

        leave(_EXIT_STATUS[0])
