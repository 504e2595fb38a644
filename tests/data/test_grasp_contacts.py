"""Every hand that carries an entity in a demo touches it: the kinematic reference attaches a held entity
to its wrist, so a grasp whose fingers closed onto nothing makes the entity float with a hand that does
not hold it (physically impossible to track)."""

import pytest

from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.data.tasks import registered_tasks

# Known defect, kept visible: the apple claw's open pre-shape reaches 43–50 mm into the table at its
# scripted pose, so the stand-off backs the hand 72–86 mm away along its palm normal and the fingers close
# on air (seeds 0–3). Strict: this test starts failing the day the script is fixed, and the mark goes.
KNOWN_EMPTY_GRASPS = {"cut_apple": "left claw backed off the apple by the table stand-off (docs/suite.md)"}


@pytest.mark.parametrize(
    "task",
    [pytest.param(t, marks=pytest.mark.xfail(strict=True, reason=KNOWN_EMPTY_GRASPS[t])) if t in KNOWN_EMPTY_GRASPS
     else t for t in registered_tasks()],
)  # fmt: skip
def test_every_holding_hand_touches_its_entity(task):
    _, demo = make_demo(task, 0, scene_config(64))
    contacts = demo.params["grasp_contacts"]
    for hand in range(2):
        if not demo.attached[:, hand].any():
            continue
        fingers = contacts.get(hand, contacts.get(str(hand)))
        assert fingers is not None, f"{task}: hand {hand} holds an entity but records no grasp"
        assert any(fingers.values()), f"{task}: hand {hand} holds its entity with no finger touching it: {fingers}"

