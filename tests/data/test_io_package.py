"""The dataset I/O package: its public names import, from the modules that own them."""

import importlib
import json

import numpy as np
import pytest

import dexfuture.data.io as dataset_io


def test_public_names_import():
    from dexfuture.data.io import (  # noqa: F401
        DEFAULT_HORIZONS,
        DatasetError,
        DatasetWriter,
        DemoDataset,
        WindowDataset,
        write_json_atomic,
    )

    assert sorted(dataset_io.__all__) == sorted(
        ["DEFAULT_HORIZONS", "DatasetError", "DatasetWriter", "DemoDataset", "WindowDataset", "write_json_atomic"]
    )
    owners = {"DatasetWriter": "writer", "DemoDataset": "reader", "WindowDataset": "windows",
              "write_json_atomic": "validation"}  # fmt: skip
    for name, module in owners.items():
        assert getattr(dataset_io, name).__module__ == f"dexfuture.data.io.{module}"
    assert issubclass(DatasetError, ValueError)


def test_old_module_is_gone():
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("dexfuture.data.dataset")


def test_write_json_atomic_keeps_format_and_rejects_nan(tmp_path):
    path = tmp_path / "info.json"
    dataset_io.write_json_atomic(path, {"shape": np.array([2, 3]), "episodes": [{"seed": np.int64(4)}]})
    assert path.read_text() == '{\n "shape": [2, 3],\n "episodes": [\n  {\n   "seed": 4\n  }\n ]\n}\n'
    with pytest.raises(ValueError):
        dataset_io.write_json_atomic(path, {"mean": float("nan")})
    assert json.loads(path.read_text())["shape"] == [2, 3]  # the old file is untouched
    assert [p.name for p in tmp_path.iterdir()] == ["info.json"]  # and no temporary is left
