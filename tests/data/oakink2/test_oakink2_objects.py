"""Object meshes as entities: convex hull or convex decomposition, mass from volume × class density,
the mesh entity in the scene (collision parts, analytic stand-ins for fingertip distances), JSON round trip."""

from __future__ import annotations

import builtins

import mujoco
import numpy as np
import pytest
import trimesh

from dexfuture.data.oakink2.layout import OakInk2Error
from dexfuture.data.oakink2.objects import MAX_PART_VERTICES, class_density, load_object
from dexfuture.sim.entities import EntitySpec, Primitive
from dexfuture.sim.scene import Scene


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("meshes")
    trimesh.creation.box(extents=(0.2, 0.03, 0.02)).export(folder / "knife.obj")
    trimesh.creation.annulus(r_min=0.05, r_max=0.07, height=0.05).export(folder / "bowl.ply")
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    box.update_faces(np.arange(len(box.faces)) >= 2)  # drop one side (two triangles): not watertight
    box.export(folder / "open_box.obj")
    trimesh.creation.icosphere(subdivisions=3, radius=0.04).apply_translation([0.3, 0.0, 0.0]).export(
        folder / "apple.obj"
    )
    return folder


def test_convex_mesh_is_one_hull_concave_mesh_is_decomposed(meshes):
    knife = load_object(meshes / "knife.obj", "O1", name="chop knife", entity_type="tool", slot=0)
    assert not knife.decomposed and len(knife.spec.primitives) == 1
    assert knife.spec.primitives[0].kind == "mesh" and np.allclose(knife.spec.primitives[0].size, (0.1, 0.015, 0.01))
    assert knife.spec.mass == pytest.approx(class_density("chop knife") * 0.2 * 0.03 * 0.02, rel=1e-6)
    bowl = load_object(meshes / "bowl.ply", "O2", name="bowl", entity_type="object", slot=1)
    assert bowl.decomposed and len(bowl.spec.primitives) > 1
    assert all(len(p.vertices) <= MAX_PART_VERTICES for p in bowl.spec.primitives)
    volume = np.pi * (0.07**2 - 0.05**2) * 0.05
    assert bowl.volume_m3 == pytest.approx(volume, rel=0.05)

    # no part fills the hole: the bowl's centre is outside every convex part
    def inside(part, point):  # in the part's own frame, below every face plane of its hull
        eq = part.hull().equations
        return bool(np.all(eq[:, :3] @ (point - np.asarray(part.pos)) + eq[:, 3] <= 0))

    centre_inside = [inside(p, np.zeros(3)) for p in bowl.spec.primitives]
    assert not any(centre_inside)
    apple = load_object(meshes / "apple.obj", "O3", name="apple", entity_type="object", slot=1)
    np.testing.assert_allclose(apple.origin_in_mesh, [0.3, 0.0, 0.0], atol=1e-3)  # recentred on its box
    # an open mesh (a box missing one side) has no volume: convex by its area, the hull's volume
    open_box = load_object(meshes / "open_box.obj", "O4", name="box", entity_type="object", slot=1)
    assert not open_box.decomposed and open_box.volume_m3 == pytest.approx(0.1 * 0.1 * 0.1, rel=1e-6)


def test_mesh_entity_json_round_trip_and_geometry(meshes):
    bowl = load_object(meshes / "bowl.ply", "O2", name="bowl", entity_type="object", slot=1).spec
    again = EntitySpec.from_json(bowl.to_json())
    assert again == bowl
    verts = bowl.surface_vertices(512)
    r = np.hypot(verts[:, 0], verts[:, 1])
    assert r.min() > 0.045 and r.max() < 0.075  # samples lie on the ring, not in its hole
    assert bowl.bps().shape == (128,) and bowl.anchors().shape == (16, 3)
    with pytest.raises(ValueError, match="mesh part needs"):
        Primitive("mesh", (0.1, 0.1, 0.1), vertices=((0, 0, 0), (1, 0, 0)))
    with pytest.raises(ValueError, match="takes no vertices"):
        Primitive("box", (0.1, 0.1, 0.1), vertices=((0, 0, 0),) * 4)


def test_mesh_entities_in_the_scene(meshes):
    knife = load_object(meshes / "knife.obj", "O1", name="chop knife", entity_type="tool", slot=0).spec
    bowl = load_object(meshes / "bowl.ply", "O2", name="bowl", entity_type="object", slot=1).spec
    scene = Scene([knife, bowl])
    m = scene.model
    mesh_geoms = scene.entity_geoms(1)
    assert np.all(m.geom_type[mesh_geoms] == mujoco.mjtGeom.mjGEOM_MESH)
    assert len(mesh_geoms) == len(bowl.primitives)
    assert scene.entity_mass[1] == pytest.approx(bowl.mass, rel=1e-6)
    proxies = scene.entity_sdf_geom_ids[1]
    assert np.all(m.geom_type[proxies] == mujoco.mjtGeom.mjGEOM_BOX) and np.all(m.geom_contype[proxies] == 0)
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)
    # place the knife's box exactly 2 cm beyond the right thumb tip along +z: the box stand-in is exact for a box
    pose = scene.read_pose(data)
    tip = pose["link_pos"][0, 27]
    scene.set_configuration(
        data, wrist_pos=pose["wrist_pos"], wrist_quat=pose["wrist_quat"], joint_pos=pose["joint_pos"],
        entity_pos=np.array([tip + [0.0, 0.0, 0.03], [0.3, 0.3, 0.9]]), entity_quat=np.tile([0, 0, 0, 1.0], (2, 1)),
    )  # fmt: skip
    assert scene.tip_entity_distances(data)[0, 0] == pytest.approx(0.02, abs=1e-6)


def test_concave_object_without_coacd_is_one_clear_line(meshes, monkeypatch):
    real_import = builtins.__import__

    def no_coacd(name, *args, **kwargs):
        if name == "coacd":
            raise ImportError("no coacd")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_coacd)
    with pytest.raises(OakInk2Error, match="concave and needs a convex decomposition, but coacd is not installed"):
        load_object(meshes / "bowl.ply", "O2", name="bowl", entity_type="object", slot=1)


def test_mesh_not_in_metres_is_refused(tmp_path):
    trimesh.creation.box(extents=(200.0, 30.0, 20.0)).export(tmp_path / "mm.obj")
    with pytest.raises(OakInk2Error, match="expected metres"):
        load_object(tmp_path / "mm.obj", "O1", name="knife", entity_type="tool", slot=0)
