"""Every hand that carries an entity in a demo touches it: the kinematic reference attaches a held entity
to its wrist, so a grasp whose fingers closed onto nothing makes the entity float with a hand that does
not hold it (physically impossible to track). (cut_apple's side claw did, until its fingertip claw: the
open pre-shape reached into the table and the stand-off backed the hand 7–9 cm away.)"""

import pytest

from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.data.tasks import registered_tasks


@pytest.mark.parametrize("task", registered_tasks())
def test_every_holding_hand_touches_its_entity(task):
    _, demo = make_demo(task, 0, scene_config(64))
    contacts = demo.params["grasp_contacts"]
    for hand in range(2):
        if not demo.attached[:, hand].any():
            continue
        fingers = contacts.get(hand, contacts.get(str(hand)))
        assert fingers is not None, f"{task}: hand {hand} holds an entity but records no grasp"
        assert any(fingers.values()), f"{task}: hand {hand} holds its entity with no finger touching it: {fingers}"

