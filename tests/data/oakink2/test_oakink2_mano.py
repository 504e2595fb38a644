"""MANO model files without chumpy (restricted unpickler) and the torch MANO kinematics."""

from __future__ import annotations

import os
import pickle
import sys

import numpy as np
import pytest
import torch
from oakink2_fixture import A_OAK, B_OAK, TOKEN, _pickle_with_chumpy_stand_in, mano_like_model

from dexfuture.data.oakink2.annotations import read_annotation
from dexfuture.data.oakink2.layout import OakInk2Error, OakInk2Layout
from dexfuture.data.oakink2.mano import ManoModel, load_mano_file
from dexfuture.data.oakink2.retarget import KEYPOINT_LINKS


def test_the_fixture_file_holds_chumpy_classes_and_a_sparse_regressor(oak_fixture):
    _, truth = oak_fixture
    raw = (truth.mano_dir / "MANO_RIGHT.pkl").read_bytes()
    assert b"chumpy.ch" in raw and b"scipy.sparse" in raw and "chumpy" not in sys.modules
    arrays = load_mano_file(truth.mano_dir / "MANO_RIGHT.pkl")
    assert arrays["shapedirs"].shape == (778, 3, 10) and isinstance(arrays["J_regressor"], np.ndarray)
    assert arrays["kintree_table"][0, 0] == 4294967295


@pytest.mark.parametrize("protocol", [0, 1, 2])
def test_every_python2_pickle_protocol_loads(tmp_path, protocol):
    """Python 2 wrote protocols 0–2: older ones rebuild chumpy objects through copy_reg._reconstructor."""
    path = tmp_path / "MANO_LEFT.pkl"
    model = mano_like_model("left", np.random.default_rng(2))
    from oakink2_fixture import _pickle_with_chumpy_stand_in as write

    write(model, path, protocol=protocol)
    if protocol < 2:
        assert b"copy_reg" in path.read_bytes()  # Python-2 module names, mapped back by the unpickler
    arrays = load_mano_file(path)
    np.testing.assert_array_equal(arrays["shapedirs"], model["shapedirs"].x)
    np.testing.assert_array_equal(arrays["J_regressor"], model["J_regressor"].toarray())


def test_unpickler_refuses_anything_but_arrays(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    path = tmp_path / "MANO_RIGHT.pkl"
    with open(path, "wb") as f:
        pickle.dump({"v_template": Evil()}, f, protocol=2)
    with pytest.raises(OakInk2Error, match=r"refuses to unpickle (posix|os)\.system") as e:
        load_mano_file(path)
    assert "\n" not in str(e.value)


def test_model_file_errors_are_one_line(tmp_path):
    rng = np.random.default_rng(0)
    model = mano_like_model("right", rng)
    del model["posedirs"]
    _pickle_with_chumpy_stand_in(model, tmp_path / "a.pkl")
    with pytest.raises(OakInk2Error, match="MANO key 'posedirs' missing"):
        load_mano_file(tmp_path / "a.pkl")
    model = mano_like_model("right", rng)
    model["weights"] = model["weights"][:, :15]
    _pickle_with_chumpy_stand_in(model, tmp_path / "b.pkl")
    with pytest.raises(OakInk2Error, match=r"weights has shape \[778, 15\], expected \[778, 16\]"):
        load_mano_file(tmp_path / "b.pkl")
    with pytest.raises(OakInk2Error, match="MANO model file missing .*mano.is.tue.mpg.de"):
        ManoModel.load(tmp_path / "nowhere", "left")


def test_kinematics_at_identity_is_the_regressed_rest_pose_and_betas_blend_the_shape(oak_fixture):
    _, truth = oak_fixture
    arrays = load_mano_file(truth.mano_dir / "MANO_LEFT.pkl")
    mano = ManoModel(arrays, side="left", origin="model")
    identity = torch.zeros(2, 16, 4, dtype=torch.float64)
    identity[..., 0] = 1.0
    betas = torch.tensor(np.random.default_rng(1).normal(size=(2, 10)))
    tsl = torch.tensor([[0.0, 0.0, 0.0], [0.1, -0.2, 0.3]])
    out = mano.forward(identity, betas, tsl)
    v_shaped = arrays["v_template"] + np.einsum("vci,bi->bvc", arrays["shapedirs"], betas.numpy())
    joints = np.einsum("jv,bvc->bjc", arrays["J_regressor"], v_shaped) + tsl.numpy()[:, None]
    np.testing.assert_allclose(out.joints.numpy(), joints, atol=1e-12)
    np.testing.assert_allclose(out.vertices.numpy(), v_shaped + tsl.numpy()[:, None], atol=1e-12)
    assert out.keypoints.shape == (2, 21, 3)
    # a 90° turn of the root about z turns every keypoint about the root joint
    quarter = identity.clone()
    quarter[:, 0] = torch.tensor([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    turned = mano.forward(quarter, betas, tsl).keypoints.numpy()
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    root = out.joints.numpy()[:, :1]
    np.testing.assert_allclose(turned - root, (out.keypoints.numpy() - root) @ rot.T, atol=1e-9)
    # origin="wrist" (OakInk2's): tsl is where the wrist joint ends up
    wrist = ManoModel(arrays, side="left").forward(quarter, betas, tsl)
    np.testing.assert_allclose(wrist.joints.numpy()[:, 0], tsl.numpy(), atol=1e-12)
    np.testing.assert_allclose(wrist.keypoints.numpy() - tsl.numpy()[:, None], turned - root, atol=1e-9)
    with pytest.raises(ValueError, match="origin must be one of"):
        ManoModel(arrays, side="left", origin="palm")


def test_fixture_mano_keypoints_land_on_our_links(oak_fixture):
    """The premise of the retargeting test: the fixture's MANO pose reproduces our hand's links."""
    root, truth = oak_fixture
    anno = read_annotation(OakInk2Layout(root), TOKEN)
    for h, side in enumerate(("right", "left")):
        mano = ManoModel.load(truth.mano_dir, side)
        kp = mano.forward(anno.mano_pose_quat_wxyz[:, h], anno.mano_betas[:, h], anno.mano_tsl[:, h]).keypoints
        ours = truth.link_pos[:, h][:, list(KEYPOINT_LINKS)] @ A_OAK.T + B_OAK
        assert np.abs(kp.numpy() - ours).max() < 1e-6  # float32 annotation tensors
