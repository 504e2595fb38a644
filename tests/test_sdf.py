"""The compiled primitive SDFs against closed forms, inside and outside each primitive."""

import numpy as np
import pytest

from dexfuture.geometry.sdf import KINDS, sdf


def test_sphere_capsule_cylinder_box_ellipsoid_closed_forms():
    p = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, 0.5], [0.2, 0.2, 0.0]])
    np.testing.assert_allclose(sdf("sphere", p, (0.1,)), [-0.1, 0.2, 0.4, np.hypot(0.2, 0.2) - 0.1])
    # capsule along z: radius 0.1, half-length 0.2 (caps at z = ±0.2)
    np.testing.assert_allclose(sdf("capsule", p, (0.1, 0.2)), [-0.1, 0.2, 0.2, np.hypot(0.2, 0.2) - 0.1])
    # cylinder along z: radius 0.1, half-length 0.2 (flat ends); (0.3, 0, 0.5) is 0.2 off the rim radially, 0.3 up
    np.testing.assert_allclose(sdf("cylinder", p, (0.1, 0.2)), [-0.1, 0.2, 0.3, np.hypot(0.2, 0.2) - 0.1])
    np.testing.assert_allclose(sdf("cylinder", [0.3, 0.0, 0.5], (0.1, 0.2)), np.hypot(0.2, 0.3))
    box = (0.1, 0.05, 0.2)
    np.testing.assert_allclose(sdf("box", p, box), [-0.05, 0.2, 0.3, np.hypot(0.1, 0.15)])
    # the ellipsoid's first-order distance is exact on its axes
    ell = (0.1, 0.2, 0.3)
    axes = np.array([[0.25, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.1]])
    np.testing.assert_allclose(sdf("ellipsoid", axes, ell), [0.15, 0.3, -0.2], atol=1e-12)


def test_shapes_sizes_and_unknown_kinds():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(4, 5, 3))
    for kind in KINDS:
        assert sdf(kind, p, (0.1, 0.2, 0.3)).shape == (4, 5)
    assert sdf("sphere", [0.0, 0.0, 0.2], [0.1]).shape == ()
    with pytest.raises(ValueError, match="unsupported primitive kind 'mesh'"):
        sdf("mesh", p, (0.1,))


def test_geom_kind_codes_name_a_geom_without_an_analytic_distance():
    import mujoco

    from dexfuture.geometry.sdf import KIND_CODE
    from dexfuture.sim.scene import geom_kind_codes

    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="1 1 0.1"/><geom type="box" size=".1 .1 .1"/>'
        '<geom type="capsule" size=".1 .2"/></worldbody></mujoco>'
    )
    assert geom_kind_codes(model, [1, 2]).tolist() == [KIND_CODE["box"], KIND_CODE["capsule"]]
    with pytest.raises(ValueError, match="mjGEOM_PLANE"):
        geom_kind_codes(model, [0, 1])
