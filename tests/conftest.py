"""Test setup: offline, caches in temp dirs, and the real G1 assets (``dwmp assets`` installs them)."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import pytest  # noqa: E402

from dwmp_data import assets  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _hf_home(tmp_path_factory):
    os.environ.setdefault("HF_HOME", str(tmp_path_factory.mktemp("hf_home")))


@pytest.fixture(scope="session")
def g1_assets():
    """The installed assets; a clear failure (not a skip) when they are missing."""
    try:
        return assets.verify()
    except assets.AssetError as e:
        pytest.fail(f"{e}\n(the Makefile's `make test` runs `dwmp assets` first)")
