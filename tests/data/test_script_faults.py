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


@pytest.mark.parametrize("seed", [0, 2])
def test_pour_mug_stays_in_the_hook_grip(seed):
    """While the demo holds it, the pouring mug stays within 8 mm of its reference pose in the right
    wrist's frame (measured 4.0 and 3.3 mm)."""
    drift = {"max": 0.0}

    def observe(t, scene, demo, frames, data):
        if not demo.attached[t, 0]:
            return
        wq = wxyz_to_xyzw(data.xquat[scene.wrist_body_ids[0]])
        sim = quat_rotate(quat_conj(wq), data.xpos[scene.entity_body_ids[0]] - data.xpos[scene.wrist_body_ids[0]])
        ref_q = frames["wrist_quat"][t, 0]
        ref = quat_rotate(quat_conj(ref_q), frames["entity_pos"][t, 0] - frames["wrist_pos"][t, 0])
        drift["max"] = max(drift["max"], float(np.linalg.norm(sim - ref)))

    row, _ = _floor("pour_mug", seed, observe)
    assert row["survived"] and drift["max"] < 0.008, (row["failed_at"], drift)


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
