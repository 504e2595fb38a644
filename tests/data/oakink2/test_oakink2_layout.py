"""OakInk2 layout: tokens, the task-id resolver, program_info order, and one-line errors for bad files."""

from __future__ import annotations

import json
import os
import pickle
import shutil

import numpy as np
import pytest
import torch
from oakink2_fixture import HASH, PROGRAM, TOKEN

from dexfuture.data.errors import DatasetError
from dexfuture.data.oakink2.annotations import primitive_of, read_annotation, read_program_extras, read_program_info
from dexfuture.data.oakink2.layout import OakInk2Error, OakInk2Layout, parse_token, resolve_task_id


def _one_line(err: pytest.ExceptionInfo) -> str:
    msg = str(err.value)
    assert "\n" not in msg and isinstance(err.value, DatasetError)
    return msg


def test_token_hash_and_malformed_token():
    assert parse_token(TOKEN) == HASH
    with pytest.raises(OakInk2Error, match="not an OakInk2 sequence token") as e:
        parse_token("scene_01__A001++seq__xyz__2023")
    _one_line(e)


def test_resolver_finds_the_sequence_and_uses_program_info_key_order(oak_fixture):
    root, _ = oak_fixture
    layout = OakInk2Layout(root)
    ref = resolve_task_id(layout, "083f7@0")
    assert ref.token == TOKEN and ref.primitive_index == 0 and ref.name == "oakink2_083f7_0"
    prims = read_program_info(layout, TOKEN)
    assert [p.key for p in prims] == list(PROGRAM)  # file order, not sorted by interval start
    first = primitive_of(layout, ref)
    assert first.lh_interval == (24, 96) and first.rh_interval == (24, 96) and first.mocap_span == (24, 96)
    second = primitive_of(layout, resolve_task_id(layout, "083f7@1"))
    assert second.lh_interval is None and second.rh_interval == (0, 24) and second.obj_list_rh


def test_resolver_errors_are_one_line(oak_copy):
    root, _ = oak_copy
    layout = OakInk2Layout(root)
    with pytest.raises(OakInk2Error, match="expected <5 hex") as e:
        resolve_task_id(layout, "083f7-0")
    _one_line(e)
    with pytest.raises(OakInk2Error, match="no sequence .* starting with 'abcde'") as e:
        resolve_task_id(layout, "abcde@0")
    _one_line(e)
    with pytest.raises(OakInk2Error, match=r"has 2 primitive\(s\) \(indices 0..1\)") as e:
        primitive_of(layout, resolve_task_id(layout, "083f7@5"))
    _one_line(e)
    # a second sequence whose hash shares the prefix: ambiguous
    other = TOKEN.replace(HASH, "083f7ffffffffffffff0")
    shutil.copy(layout.anno_path(TOKEN), layout.anno_path(other))
    with pytest.raises(OakInk2Error, match="prefix '083f7' is ambiguous") as e:
        resolve_task_id(layout, "083f7@0")
    assert TOKEN in _one_line(e) and other in str(e.value)
    layout.anno_path(other).unlink()
    layout.program_info_path(TOKEN).unlink()
    with pytest.raises(OakInk2Error, match="program_info.json|missing \\(program_info") as e:
        resolve_task_id(layout, "083f7@0")
    _one_line(e)
    with pytest.raises(OakInk2Error, match="anno_preview.*not found") as e:
        OakInk2Layout(root / "nowhere").tokens()
    _one_line(e)


def test_program_extras(oak_copy):
    root, _ = oak_copy
    layout = OakInk2Layout(root)
    extras = read_program_extras(layout, TOKEN, list(PROGRAM)[1])
    assert extras == {"description": "step 1", "task_target": "cut the bowl", "has_pdg": True}
    layout.program_path("desc_info", TOKEN).write_text("[1, 2")
    with pytest.raises(OakInk2Error, match="desc_info.*not valid JSON") as e:
        read_program_extras(layout, TOKEN, list(PROGRAM)[0])
    _one_line(e)
    layout.program_path("desc_info", TOKEN).unlink()
    layout.program_path("pdg", TOKEN).unlink()
    assert read_program_extras(layout, TOKEN, list(PROGRAM)[0])["has_pdg"] is False


def test_program_info_layout_errors(oak_copy):
    root, _ = oak_copy
    layout = OakInk2Layout(root)
    path = layout.program_info_path(TOKEN)
    for content, needle in (
        ("{not json", "not valid JSON"),
        (json.dumps({"banana": {"primitive": "x"}}), "not an interval pair"),
        (json.dumps({"(None, None)": {"primitive": "x"}}), "not both None"),
        (json.dumps({"((5, 2), None)": {"primitive": "x"}}), "start < end"),
        (json.dumps({"((0, 2), None)": {"obj_list": []}}), "'primitive' entry"),
        (json.dumps({"((0, 2), None)": {"primitive": "x", "obj_list_rh": "O1"}}), "obj_list_rh must be a list"),
    ):
        path.write_text(content)
        with pytest.raises(OakInk2Error, match=needle) as e:
            read_program_info(layout, TOKEN)
        assert str(path) in _one_line(e)


def _rewrite(layout, change):
    with open(layout.anno_path(TOKEN), "rb") as f:
        anno = pickle.load(f)
    change(anno)
    with open(layout.anno_path(TOKEN), "wb") as f:
        pickle.dump(anno, f)


def test_annotation_reads_and_rejects_layouts_it_does_not_understand(oak_copy):
    root, _ = oak_copy
    layout = OakInk2Layout(root)
    anno = read_annotation(layout, TOKEN)
    assert anno.mano_pose_quat_wxyz.shape == (96, 2, 16, 4) and anno.mano_tsl.shape == (96, 2, 3)
    assert anno.camera_key(None) == "103422071983"  # the camera cam_def calls egocentric
    assert anno.camera_key("allocentric_top") == "022132421018"
    assert anno.nearest_color_frames([0, 1, 2, 5, 7, 95]).tolist() == [0, 0, 0, 1, 2, 23]
    assert anno.color_clock() == "color"  # ids 0..23 count 30 Hz frames beside 96 mocap frames
    anno.color_frame_ids = np.arange(0, 96, 4)  # the other numbering: colour frames named by mocap ids
    assert anno.color_clock() == "mocap" and anno.nearest_color_frames([0, 5, 7, 95]).tolist() == [0, 4, 8, 92]
    with pytest.raises(OakInk2Error, match="camera 'nope' not in cam_intr") as e:
        anno.camera_key("nope")
    _one_line(e)

    def drop_key(a):
        del a["obj_transf"]

    def bad_shape(a):
        a["raw_mano"][3]["rh__pose_coeffs"] = torch.zeros(1, 15, 4)

    def no_betas(a):
        del a["raw_mano"][0]["lh__betas"]

    shape_msg = r"raw_mano\[3\]\['rh__pose_coeffs'\]: shape \[1, 15, 4\], expected \[1, 16, 4\]"
    for change, needle in ((drop_key, r"missing key\(s\) \['obj_transf'\]"), (bad_shape, shape_msg),
                           (no_betas, "raw_mano\\[0\\] has no 'lh__betas'")):  # fmt: skip
        shutil.copy(root / "anno_preview" / f"{TOKEN}.pkl", root / "backup.pkl")
        _rewrite(layout, change)
        with pytest.raises(OakInk2Error, match=needle) as e:
            read_annotation(layout, TOKEN)
        assert str(layout.anno_path(TOKEN)) in _one_line(e)
        shutil.copy(root / "backup.pkl", layout.anno_path(TOKEN))

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    _rewrite(layout, lambda a: a.update(raw_smplx=Evil()))
    with pytest.raises(OakInk2Error, match=r"refuses to unpickle (posix|os)\.system \(an OakInk2 annotation") as e:
        read_annotation(layout, TOKEN)
    _one_line(e)
    layout.anno_path(TOKEN).write_bytes(b"garbage")
    with pytest.raises(OakInk2Error, match="cannot unpickle") as e:
        read_annotation(layout, TOKEN)
    _one_line(e)
    layout.anno_path(TOKEN).unlink()
    with pytest.raises(OakInk2Error, match="missing \\(annotation of sequence") as e:
        read_annotation(layout, TOKEN)
    _one_line(e)


def test_object_mesh_lookup(oak_copy):
    root, _ = oak_copy
    layout = OakInk2Layout(root)
    assert layout.object_mesh_path("O01@0001@00001").suffix == ".obj"
    assert layout.object_mesh_path("O02@0007@00003").parent.parent.parent.name == "object_repair"
    folder = layout.object_mesh_path("O01@0001@00001").parent
    shutil.copy(folder / "O01@0001@00001.obj", folder / "second.ply")
    with pytest.raises(OakInk2Error, match="expected exactly one .obj or .ply mesh, found 2") as e:
        layout.object_mesh_path("O01@0001@00001")
    _one_line(e)
    with pytest.raises(OakInk2Error, match="object 'O09@0000@00000': no mesh folder") as e:
        layout.object_mesh_path("O09@0000@00000")
    _one_line(e)
