"""Pins for the task-script faults of docs/policies.md ("Known limits") and docs/suite.md, each on a fixed seed.

Measured before the fix (seeds 5000–5007 of ``benchmarks/grasps.py``): the shear_paper sheet 24–52 mm
off its reference after 8 floor steps; stir_bowl's release peaking at 8–11 rad/s with the left fingers
0.5 rad behind; wipe_board_small's right index up to 0.7 rad off its still reference; pour_mug's mug
slipping > 1 cm in 3 of 8 seeds.
"""

import numpy as np
import pytest

from dexfuture.data.demos.base import PHASES, record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.data.demos.tasks.helpers import MAX_OPEN_SPEED
from dexfuture.eval.floor import replay_pd
from dexfuture.geometry.rotations import quat_conj, quat_rotate, wxyz_to_xyzw
from dexfuture.sim.hands.mano import DOF_NAMES

INDEX_FLEX = [DOF_NAMES.index(f"j_index{s}") for s in ("1z", "2", "3")]


def _floor(task: str, seed: int, observe):
    scene, demo = make_demo(task, seed, scene_config(64))
    frames, _, _ = record_demo(scene, demo)
    meta = {"task": task, "seed": seed, "entities": [e.to_json() for e in scene.entities]}
    row = replay_pd(frames, meta, observe=lambda t, sc, data: observe(t, scene, demo, frames, data))
    return row, demo


@pytest.mark.parametrize("seed", [0, 2, 3, 5, 7])
def test_shear_paper_sheet_stays_in_the_tray_grip(seed):
    """The sheet lies on the palm-up fingers, nearly straight and reaching past its centre of mass, with no
    thumb clamp (``tray_grasp``): after the reset settling and 8 floor steps it is 0.0–1.1 mm off its
    reference on these seeds (seeds 0–23:
    at most 2.3 mm). With the edge grasp it pivoted out of the grip during the settling on seeds 2, 3,
    5 and 7 (7–38 mm, then 37–63 mm by step 8)."""
    off = {}

    def observe(t, scene, demo, frames, data):
        if t == 8:
            off["m"] = float(np.linalg.norm(data.xpos[scene.entity_body_ids[1]] - frames["entity_pos"][8, 1]))

    _floor("shear_paper", seed, observe)
    assert off["m"] < 0.005, off


@pytest.mark.parametrize("seed", [0, 1])
def test_stir_bowl_release_opens_at_a_plausible_speed(seed):
    scene, demo = make_demo("stir_bowl", seed, scene_config(64))
    release = demo.phase == PHASES.index("release")
    speed = np.abs(np.gradient(demo.joint_pos[:, 1], 1.0 / demo.fps, axis=0))[release].max()
    assert speed <= MAX_OPEN_SPEED + 0.1, speed  # measured 3.0 rad/s (was 8–11)


def test_wipe_board_small_index_follows_its_reference_while_wiping():
    """The brush grasp wraps round the handle clear of the bristle face, so the board under the brush no
    longer pushes the index finger off its reference (measured 0.02 rad over the use phase, seed 1)."""
    err = {"max": 0.0, "use_steps": 0}

    def observe(t, scene, demo, frames, data):
        if PHASES[demo.phase[t]] == "use":
            q = data.qpos[scene.joint_qpos_adr[0]][INDEX_FLEX]
            err["max"] = max(err["max"], float(np.abs(q - frames["joint_pos"][t, 0, INDEX_FLEX]).max()))
            err["use_steps"] += 1

    _floor("wipe_board_small", 1, observe)
    assert err["use_steps"] > 30 and err["max"] < 0.15, err


def _tool_drift_in_wrist_mm(task: str, seed: int) -> tuple[dict, float]:
    """(floor row, largest distance (mm) of the right hand's tool from its reference position in the wrist
    frame while the demo holds it)."""
    drift = {"max": 0.0}

    def observe(t, scene, demo, frames, data):
        if not demo.attached[t, 0]:
            return
        wq = wxyz_to_xyzw(data.xquat[scene.wrist_body_ids[0]])
        sim = quat_rotate(quat_conj(wq), data.xpos[scene.entity_body_ids[0]] - data.xpos[scene.wrist_body_ids[0]])
        ref_q = frames["wrist_quat"][t, 0]
        ref = quat_rotate(quat_conj(ref_q), frames["entity_pos"][t, 0] - frames["wrist_pos"][t, 0])
        drift["max"] = max(drift["max"], float(np.linalg.norm(sim - ref)))

    row, _ = _floor(task, seed, observe)
    return row, 1000.0 * drift["max"]


@pytest.mark.parametrize("seed", [0, 2])
def test_pour_mug_stays_in_the_hook_grip(seed):
    """While the demo holds it, the pouring mug stays within 8 mm of its reference pose in the right
    wrist's frame (measured 4.0 and 3.3 mm)."""
    row, drift_mm = _tool_drift_in_wrist_mm("pour_mug", seed)
    assert row["survived"] and drift_mm < 8.0, (row["failed_at"], drift_mm)


@pytest.mark.parametrize("seed", [0, 1])
def test_cut_apple_stays_under_the_fingertip_claw(seed):
    """The apple stands on its flat base under the claw's fingertip while the knife saws its top: the PD
    floor completes the cut with the apple at most 1.6–1.8 mm off its reference (measured). A bare sphere
    squirted out sideways at ~10 cm/s under the fingertip and the knife; held by the side claw it rolled
    2.5–4 cm away and the cut was never completed."""
    off = []

    def observe(t, scene, demo, frames, data):
        off.append(float(np.linalg.norm(data.xpos[scene.entity_body_ids[1]] - frames["entity_pos"][t, 1])))

    row, _ = _floor("cut_apple", seed, observe)
    assert row["success"] and row["completed"], row
    assert max(off) < 0.005, max(off)


@pytest.mark.parametrize(("task", "seed"), [("wipe_board_big", 0), ("wipe_board_small", 1), ("stir_bowl", 1)])
def test_used_tools_stay_in_their_squeezed_grip(task, seed):
    """The brush and the spoon, gripped past their planned press (``BRUSH_GRIP_SQUEEZE``,
    ``SPOON_GRIP_SQUEEZE``), stay within 10 mm of their place in the right hand through the PD floor's
    whole episode (measured 3.3, 3.5, 5.4 mm). Gripped by their weight alone they slipped out while wiping
    or stirring: 29.5, 47.3 and 25.3 mm, and the episode failed (seeds 0–3: 1 / 4, 0 / 4 and 3 / 4
    survived, against 4 / 4, 3 / 4 and 4 / 4 squeezed)."""
    row, drift_mm = _tool_drift_in_wrist_mm(task, seed)
    assert row["survived"] and drift_mm < 10.0, (row["failed_at"], drift_mm)


@pytest.mark.parametrize(
    ("task", "module", "name"),
    [("wipe_board_big", "wipe", "BRUSH_GRIP_SQUEEZE"), ("stir_bowl", "stir", "SPOON_GRIP_SQUEEZE")],
)
def test_a_grip_squeeze_closes_only_the_holding_hands_flexion_joints(task, module, name, monkeypatch):
    """The squeezed demo differs from the unsqueezed one (same seed) only in the right hand's flexion
    angles (the thumb's only where the grasp says so: the spoon's, not the brush's), by the squeeze while it
    holds its tool, and records the squeeze. (Not every seed draws the same numbers squeezed: the brush grip
    of wipe_board_small's seed 0, squeezed, comes nearer the table than the wrapped grasp may, and the
    script takes its other branch.)"""
    import importlib

    script = importlib.import_module(f"dexfuture.data.demos.tasks.{module}")
    amount = getattr(script, name)
    assert amount > 0.0
    scene, squeezed = make_demo(task, 0, scene_config(64))
    hand = scene.hands[0]
    monkeypatch.setattr(script, name, 0.0)
    _, plain = make_demo(task, 0, scene_config(64))
    assert squeezed.params["grasp_press"][0]["squeeze_rad"] == amount
    assert (
        plain.params["grasp_press"][0]["squeeze_rad"] == 0.0 and squeezed.params["grasp_press"][1]["squeeze_rad"] == 0
    )
    np.testing.assert_array_equal(squeezed.wrist_pos, plain.wrist_pos)
    np.testing.assert_array_equal(squeezed.joint_pos[:, 1], plain.joint_pos[:, 1])  # the left hand is as it was
    diff = squeezed.joint_pos[:, 0] - plain.joint_pos[:, 0]
    thumb = np.char.startswith(np.array(hand.dof_names), "j_thumb")
    assert squeezed.params["grasp_press"][0]["squeeze_thumb"] == (task == "stir_bowl")
    flex = np.asarray(hand.flexion_mask, bool) & (~thumb | squeezed.params["grasp_press"][0]["squeeze_thumb"])
    np.testing.assert_array_equal(diff[:, ~flex], 0.0)
    held = squeezed.attached[:, 0]
    unclipped = np.abs(squeezed.joint_pos[held, 0][:, flex] - hand.dof_upper[flex]) > 1e-9
    np.testing.assert_allclose(diff[held][:, flex][unclipped], amount, atol=1e-9)
    assert np.abs(diff).max() <= amount + 1e-9
