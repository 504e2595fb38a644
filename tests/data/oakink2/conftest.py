"""Fixtures: one OakInk2-layout folder (with MANO-like model files) and its conversion, shared per session."""

from __future__ import annotations

import shutil

import pytest
from oakink2_fixture import write_oakink2_fixture


@pytest.fixture(scope="session")
def oak_fixture(tmp_path_factory):
    """(root, truth) of the OakInk2 fixture; tests that modify it copy it first (:func:`oak_copy`)."""
    root = tmp_path_factory.mktemp("oakink2") / "OakInk2"
    truth = write_oakink2_fixture(root)
    return root, truth


@pytest.fixture
def oak_copy(oak_fixture, tmp_path):
    """A private copy of the fixture folder to break."""
    root, truth = oak_fixture
    dst = tmp_path / "OakInk2"
    shutil.copytree(root, dst)
    return dst, truth


@pytest.fixture(scope="session")
def converted(oak_fixture, tmp_path_factory):
    """The fixture's task 083f7@0 converted with RGB (the dataset path and the seconds it took)."""
    import time

    from dexfuture.data.oakink2.convert import ConvertConfig, convert

    root, truth = oak_fixture
    out = tmp_path_factory.mktemp("converted") / "oak_ds"
    t0 = time.time()
    convert(out, ConvertConfig(root=root, mano_dir=truth.mano_dir, tasks=("083f7@0",), image_size=64),
            progress=False)  # fmt: skip
    return out, time.time() - t0
