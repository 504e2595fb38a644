"""Tracking errors, failure thresholds, grace period, success rule and episode metrics (DESIGN §6)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexfuture.metrics import (
    CONTACT_LOST_FRAMES,
    CONTACT_LOST_M,
    CONTACT_REF_M,
    ERROR_SHAPES,
    GRACE_STEPS,
    SUCCESS_MARGIN_STEPS,
    EpisodeMetrics,
    FailureThresholds,
    episode_rows,
    failed,
    failure_terms,
    group_by_task,
    lost_contacts,
    summarize,
    tracking_errors,
)
from dexfuture.sim.hands import get_hand
from dexfuture.targets import LiveState, Reference

HANDS = (get_hand("mano", "right"), get_hand("mano", "left"))
TIPS = HANDS[0].tip_indices  # thumb, index, middle, ring, pinky = 27, 5, 10, 20, 15


def _state(batch=(), cls=LiveState, **overrides):
    ident = np.broadcast_to([0.0, 0.0, 0.0, 1.0], batch + (2, 4))
    data = {name: np.zeros(batch + shape) for name, shape in cls.field_shapes().items()}
    data["wrist_quat"] = ident.copy()
    data["entity_quat"] = ident.copy()
    data.update(overrides)
    return cls(**data)


def zero_errors(batch=()):
    return {k: np.zeros(batch + s) for k, s in ERROR_SHAPES.items()}


# -- tracking errors ---------------------------------------------------------------------------------


def test_tracking_errors_hand_computed():
    link_ref = np.zeros((2, 28, 3))
    link_cur = np.zeros((2, 28, 3))
    link_cur[0, 27] = [0.03, 0.04, 0.0]  # right thumb tip: 5 cm
    link_cur[1, 15] = [0.0, 0.0, 0.02]  # left pinky tip: 2 cm
    link_cur[0, 1] = [0.0, 0.11, 0.0]  # right level-1 link (index1y): 11 cm
    link_cur[1, 3] = [0.22, 0.0, 0.0]  # left level-2 link (index2): 22 cm
    ref = _state(
        cls=Reference,
        link_pos=link_ref,
        entity_pos=np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]),
        wrist_pos=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.1]]),
    )
    q_obj = Rotation.from_euler("y", 45, degrees=True).as_quat()
    q_wrist = Rotation.from_euler("x", -30, degrees=True).as_quat()
    live = _state(
        link_pos=link_cur,
        entity_pos=np.array([[0.0, 0.06, 0.08], [1.0, 1.0, 1.0]]),
        entity_quat=np.array([[0.0, 0.0, 0.0, 1.0], -q_obj]),
        wrist_quat=np.array([q_wrist, [0.0, 0.0, 0.0, 1.0]]),
    )
    e = tracking_errors(ref, live, HANDS)
    assert {k: v.shape for k, v in e.items()} == ERROR_SHAPES
    np.testing.assert_allclose(e["entity_pos_err"], [0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(e["entity_rot_err"], [0.0, np.pi / 4], atol=1e-12)
    np.testing.assert_allclose(e["wrist_pos_err"], [0.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(e["wrist_rot_err"], [np.pi / 6, 0.0], atol=1e-12)
    np.testing.assert_allclose(e["tip_err"][0], [0.05, 0, 0, 0, 0], atol=1e-12)  # thumb first
    np.testing.assert_allclose(e["tip_err"][1], [0, 0, 0, 0, 0.02], atol=1e-12)  # pinky last
    assert e["link_err"][0, 27] == pytest.approx(0.05)
    assert e["level1_err"][0] == pytest.approx(0.11 / 11)  # 11 level-1 links
    assert e["level2_err"][0] == pytest.approx(0.0)
    assert e["level2_err"][1] == pytest.approx(0.22 / 11)
    np.testing.assert_allclose(e["non_tip_err"], [0.11 / 22, 0.22 / 22], atol=1e-12)  # tips excluded


def test_tracking_errors_batched():
    rng = np.random.default_rng(0)
    ref = _state((4, 3), Reference, link_pos=rng.normal(size=(4, 3, 2, 28, 3)))
    live = _state((4, 3), link_pos=rng.normal(size=(4, 3, 2, 28, 3)))
    e = tracking_errors(ref, live, HANDS)
    for k, s in ERROR_SHAPES.items():
        assert e[k].shape == (4, 3) + s
    one = tracking_errors(ref[2, 1], live[2, 1], HANDS)
    for k in e:
        np.testing.assert_allclose(e[k][2, 1], one[k])


# -- thresholds --------------------------------------------------------------------------------------


def test_threshold_values():
    th = FailureThresholds.test()
    assert th.entity_pos == pytest.approx(0.058)
    assert th.entity_rot == pytest.approx(np.deg2rad(87))
    assert th.tip_by_finger() == pytest.approx(
        {
            "thumb": 0.04 / 0.7,
            "index": 0.045 / 0.7,
            "middle": 0.05 / 0.7,
            "ring": 0.06 / 0.7,
            "pinky": 0.06 / 0.7,
        }
    )
    np.testing.assert_allclose(th.tips, np.array([4, 4.5, 5, 6, 6]) / 100 / 0.7)
    assert th.level1 == pytest.approx(0.1) and th.level2 == pytest.approx(0.08 / 0.7)
    assert th.grace_steps == 8
    tr = FailureThresholds.train()
    assert tr.entity_pos == pytest.approx(1.5 * 0.058)
    np.testing.assert_allclose(tr.tips, 1.5 * th.tips)
    assert FailureThresholds.train(2.0).level2 == pytest.approx(2 * th.level2)


@pytest.mark.parametrize("finger_i,finger", list(enumerate(("thumb", "index", "middle", "ring", "pinky"))))
def test_tip_threshold_per_finger(finger_i, finger):
    th = FailureThresholds.test()
    limit = th.tip_by_finger()[finger]
    for hand in (0, 1):
        e = zero_errors()
        e["tip_err"][hand, finger_i] = limit * 0.999
        assert not failed(e, th)
        e["tip_err"][hand, finger_i] = limit * 1.001
        assert failed(e, th)
        assert failure_terms(e, th)["tip"][hand]
    # a thumb error that would fail the thumb passes as ring error (ring threshold is larger)
    e = zero_errors()
    e["tip_err"][0, 3] = 0.04 / 0.7 * 1.2
    assert not failed(e, th)


def test_entity_and_link_group_criteria():
    th = FailureThresholds.test()
    for key, limit in (
        ("entity_pos_err", th.entity_pos),
        ("entity_rot_err", th.entity_rot),
        ("level1_err", th.level1),
        ("level2_err", th.level2),
    ):
        e = zero_errors()
        e[key][1] = limit * 0.99
        assert not failed(e, th), key
        e[key][1] = limit * 1.01
        assert failed(e, th), key
    # a single far link does not fail if the group's mean stays under the threshold
    hand = HANDS[0]
    link_cur = np.zeros((2, 28, 3))
    link_cur[0, hand.level1_links[0]] = [0.5, 0, 0]  # 50 cm, mean over 11 links = 4.5 cm
    errs = tracking_errors(_state(cls=Reference), _state(link_pos=link_cur), HANDS)
    assert not failed(errs, th)
    assert failed(errs, FailureThresholds.test().scaled(0.4))


def test_failed_batched_and_grace():
    th = FailureThresholds.test()
    e = zero_errors((4,))
    e["entity_pos_err"][2, 0] = 1.0
    np.testing.assert_array_equal(failed(e, th), [False, False, True, False])
    np.testing.assert_array_equal(failed(e, th, step=7), [False] * 4)
    np.testing.assert_array_equal(failed(e, th, step=8), [False, False, True, False])
    np.testing.assert_array_equal(failed(e, th, step=np.array([0, 0, 9, 0])), [False, False, True, False])


# -- episode accumulator -----------------------------------------------------------------------------


def _bad():
    e = zero_errors()
    e["entity_pos_err"][0] = 1.0
    return e


def test_grace_period_in_episode():
    m = EpisodeMetrics(1)
    for step in range(8):
        assert not m.update(_bad())[0], step  # steps 0..7 cannot fail
    assert m.update(_bad())[0]  # step 8 fails
    assert m.failed_at[0] == 8
    res = m.finish(ref_length=100)
    assert not res["success"][0] and res["failed_at"][0] == 8 and res["steps"][0] == 9
    m.update(_bad())  # ignored after failure
    assert m.steps[0] == 9


@pytest.mark.parametrize("reached_offset,success", [(5, True), (6, False), (1, True)])
def test_success_rule_boundary(reached_offset, success):
    ref_length = 40
    m = EpisodeMetrics(1)
    for _ in range(ref_length - reached_offset):
        m.update(zero_errors())
    assert m.finish(ref_length=ref_length)["success"][0] == success
    # explicit progress index overrides the step count
    assert m.finish(reached_step=ref_length - 5, ref_length=ref_length)["success"][0]
    assert not m.finish(reached_step=ref_length - 6, ref_length=ref_length)["success"][0]


def test_failure_prevents_success():
    m = EpisodeMetrics(1)
    for step in range(30):
        m.update(_bad() if step == 10 else zero_errors())
    res = m.finish(reached_step=30, ref_length=30)
    assert not res["success"][0] and res["failed_at"][0] == 10 and res["steps"][0] == 11


def test_error_means_are_over_steps_not_last_step():
    m = EpisodeMetrics(1)
    values = [0.01, 0.02, 0.06]  # m
    for v in values:
        e = zero_errors()
        e["entity_pos_err"][:] = [v, 3 * v]  # mean over the 2 entities = 2v
        e["entity_rot_err"][:] = [np.deg2rad(10 * v * 100), 0.0]  # mean = 5·v·100 deg
        e["non_tip_err"][:] = [v, v]
        e["tip_err"][0] = v
        e["tip_err"][1] = 0.0  # mean over 10 tips = v / 2
        m.update(e)
    res = m.finish(ref_length=4)
    mean_v = np.mean(values)
    assert res["E_t"][0] == pytest.approx(100 * 2 * mean_v)
    assert res["E_r"][0] == pytest.approx(5 * mean_v * 100)
    assert res["E_j"][0] == pytest.approx(100 * mean_v)
    assert res["E_ft"][0] == pytest.approx(100 * mean_v / 2)
    assert res["E_t"][0] != pytest.approx(100 * 2 * values[-1])


def test_batched_accumulator_one_env_fails_early():
    n = 3
    m = EpisodeMetrics(n)
    ref_length = 20
    active = np.array([True, True, True])
    for step in range(ref_length - 1):
        e = zero_errors((n,))
        e["tip_err"][:, :, :] = 0.01
        if step == 9:
            e["tip_err"][1, 1, 0] = 0.5  # env 1, left thumb
        fail = m.update(e, active_mask=active)
        if step == 9:
            np.testing.assert_array_equal(fail, [False, True, False])
        active = active & ~fail
        if step == 14:
            active[2] = False  # env 2 stops (e.g. time-out) before the end
    res = m.finish(ref_length=ref_length)
    np.testing.assert_array_equal(res["success"], [True, False, True])  # env 2 reached 15 = 20 − 5
    np.testing.assert_array_equal(res["steps"], [19, 10, 15])
    np.testing.assert_array_equal(res["failed_at"], [-1, 9, -1])
    assert res["E_ft"][0] == pytest.approx(1.0)
    assert res["E_ft"][1] == pytest.approx(100 * (10 * 0.01 + (0.5 - 0.01) / 10) / 10)  # includes failing step
    np.testing.assert_array_equal(np.isfinite(res["E_t"]), [True] * 3)

    rows = m.rows(ref_length=ref_length, task=["cut", "cut", "pour"])
    assert rows[1]["failed_at"] == 9 and rows[0]["failed_at"] is None
    assert rows[2]["task"] == "pour"

    m.reset(np.array([False, True, False]))
    assert m.steps[1] == 0 and m.failed_at[1] == -1 and m.steps[0] == 19
    m.update(zero_errors((n,)))
    assert m.steps[1] == 1


def test_per_env_ref_length_and_empty_env():
    m = EpisodeMetrics(2)
    for _ in range(10):
        m.update(zero_errors((2,)), active_mask=np.array([True, False]))
    res = m.finish(ref_length=np.array([15, 15]))
    assert res["success"][0] and not res["success"][1]
    assert np.isnan(res["E_t"][1])


# -- summaries ---------------------------------------------------------------------------------------


def test_summarize_and_group_by_task():
    rows = [
        {"task": "cut", "success": True, "E_t": 1.0, "E_r": 10.0, "E_j": 2.0, "E_ft": 3.0, "steps": 10},
        {"task": "cut", "success": False, "E_t": 3.0, "E_r": 20.0, "E_j": 4.0, "E_ft": 5.0, "steps": 20},
        {"task": "pour", "success": True, "E_t": 2.0, "E_r": 30.0, "E_j": 6.0, "E_ft": 7.0, "steps": 30},
        {"task": "pour", "success": True, "E_t": float("nan"), "E_r": float("nan"), "E_j": float("nan"),
         "E_ft": float("nan"), "steps": 0},
    ]  # fmt: skip
    s = summarize(rows)
    assert s["episodes"] == 4
    assert s["SR"] == pytest.approx(75.0)
    assert s["E_t"] == pytest.approx(2.0)  # NaN episode skipped
    assert s["E_r"] == pytest.approx(20.0)
    by = group_by_task(rows)
    assert list(by) == ["cut", "pour"]
    assert by["cut"]["SR"] == pytest.approx(50.0) and by["cut"]["E_j"] == pytest.approx(3.0)
    assert by["pour"]["SR"] == pytest.approx(100.0) and by["pour"]["E_ft"] == pytest.approx(7.0)
    assert summarize(rows, success_only_errors=True)["E_t"] == pytest.approx(1.5)
    assert summarize([])["episodes"] == 0


def test_episode_rows_roundtrip_into_summary():
    m = EpisodeMetrics(2)
    for _ in range(12):
        m.update(zero_errors((2,)))
    rows = episode_rows(m.finish(ref_length=np.array([17, 18])), task="wipe")
    assert [r["success"] for r in rows] == [True, False]
    assert group_by_task(rows)["wipe"]["SR"] == pytest.approx(50.0)


# -- strict thresholds and the pinned step constants (DESIGN §6) ----------------------------------


def _exactly_at(th: FailureThresholds):
    """(label, errors) pairs: one criterion of one hand set exactly to its threshold."""
    for hand in (0, 1):
        for key, limit in (("entity_pos_err", th.entity_pos), ("entity_rot_err", th.entity_rot),
                           ("level1_err", th.level1), ("level2_err", th.level2)):  # fmt: skip
            e = zero_errors()
            e[key][hand] = limit
            yield f"{key}[{hand}]", e, key, (hand,)
        for i, limit in enumerate(th.tips):
            e = zero_errors()
            e["tip_err"][hand, i] = limit
            yield f"tip_err[{hand},{i}]", e, "tip_err", (hand, i)


@pytest.mark.parametrize("th", [FailureThresholds.test(), FailureThresholds.train()], ids=["test", "train"])
def test_error_exactly_at_a_threshold_does_not_fail(th):
    """An error strictly above its threshold fails: equality passes, the next float up fails."""
    for label, e, key, idx in _exactly_at(th):
        assert not failed(e, th), label
        assert not failed(e, th, step=th.grace_steps), label
        assert not any(np.any(v) for v in failure_terms(e, th).values()), label
        e[key][idx] = np.nextafter(e[key][idx], np.inf)
        assert failed(e, th), label
        assert failed(e, th, step=th.grace_steps), label


def test_error_exactly_at_threshold_in_an_episode_runs_to_success():
    th = FailureThresholds.test()
    m = EpisodeMetrics(1, th)
    e = zero_errors()
    e["entity_pos_err"][:] = th.entity_pos
    e["tip_err"][:] = th.tips
    e["level1_err"][:] = th.level1
    for _ in range(30):
        assert not m.update(e)[0]
    assert m.finish(ref_length=30 + 1 + SUCCESS_MARGIN_STEPS)["success"][0]


def test_step_constants_match_the_design():
    """Grace 8 steps, success margin 4 steps (the env and the metrics read these, DESIGN §6)."""
    assert GRACE_STEPS == 8 and FailureThresholds().grace_steps == GRACE_STEPS
    assert SUCCESS_MARGIN_STEPS == 4
    m = EpisodeMetrics(2)
    res = m.finish(reached_step=np.array([40 - 1 - SUCCESS_MARGIN_STEPS, 40 - 2 - SUCCESS_MARGIN_STEPS]),
                   ref_length=40)  # fmt: skip
    np.testing.assert_array_equal(res["success"], [True, False])


# ---- survival, completion and the missing-contact rule (issue 12) ------------------------------
def _tips(ref_mm, sim_mm, n=1):
    ref = np.full((n, 2, 5), 0.05)
    sim = np.full((n, 2, 5), 0.05)
    ref[:, 0, 1], sim[:, 0, 1] = ref_mm / 1000, sim_mm / 1000  # the right index fingertip
    return ref, sim


def test_missing_contact_fails_after_three_frames():
    m = EpisodeMetrics(1)
    for _ in range(GRACE_STEPS):
        assert not m.update(zero_errors((1,)), tip_dist=_tips(5, 30))[0]  # grace: counted, cannot fail
    m.reset()
    for _ in range(GRACE_STEPS):
        m.update(zero_errors((1,)))
    assert not m.update(zero_errors((1,)), tip_dist=_tips(5, 30))[0]
    assert not m.update(zero_errors((1,)), tip_dist=_tips(5, 30))[0]
    assert m.update(zero_errors((1,)), tip_dist=_tips(5, 30))[0]  # the 3rd consecutive frame without contact
    row = m.rows(ref_length=100)[0]
    assert row["failed_by"] == "contact" and not row["survived"] and not row["success"]


def test_contact_regained_resets_the_count_and_far_reference_tips_do_not_count():
    m = EpisodeMetrics(1)
    for _ in range(GRACE_STEPS):
        m.update(zero_errors((1,)))
    for sims in ((30, 30, 12), (30, 30, 14.9), (30, 30, 5)):  # 12 mm ≤ 5 + 10: touching again; 14.9 too
        for s in sims:
            assert not m.update(zero_errors((1,)), tip_dist=_tips(5, s))[0]
    for _ in range(10):  # the reference tip is 11 mm away: not a contact, whatever the simulation does
        assert not m.update(zero_errors((1,)), tip_dist=_tips(11, 80))[0]
    assert lost_contacts(*_tips(CONTACT_REF_M * 1000, CONTACT_REF_M * 1000 + CONTACT_LOST_M * 1000 + 0.1))[0, 0, 1]
    assert not lost_contacts(*_tips(CONTACT_REF_M * 1000 + 0.1, 100))[0, 0, 1]


def test_success_is_survival_and_completion():
    m = EpisodeMetrics(3)
    for _ in range(20):
        m.update(zero_errors((3,)))
    rows = m.rows(ref_length=21, completed=np.array([True, False, True]), task="t")
    assert [r["survived"] for r in rows] == [True, True, True]
    assert [r["completed"] for r in rows] == [True, False, True]
    assert [r["success"] for r in rows] == [True, False, True]
    s = summarize(rows)
    assert s["SR"] == pytest.approx(200 / 3) and s["survival"] == 100.0 and s["completion"] == pytest.approx(200 / 3)
    # rows read back from a CSV carry strings
    csv_rows = [{**r, "success": str(r["success"]), "survived": str(r["survived"]), "completed": str(r["completed"])}
                for r in rows]  # fmt: skip
    assert summarize(csv_rows)["SR"] == s["SR"] and summarize(csv_rows)["completion"] == s["completion"]


def test_metrics_state_roundtrip_keeps_contact_counts():
    m = EpisodeMetrics(2)
    for _ in range(GRACE_STEPS):
        m.update(zero_errors((2,)))
    for _ in range(CONTACT_LOST_FRAMES - 1):
        assert not m.update(zero_errors((2,)), tip_dist=_tips(5, 30, n=2)).any()
    other = EpisodeMetrics(2)
    other.set_state(m.get_state())
    assert np.array_equal(other.lost_frames, m.lost_frames) and other.lost_frames.max() == CONTACT_LOST_FRAMES - 1
    a, b = m.update(zero_errors((2,)), tip_dist=_tips(5, 30, n=2)), other.update(
        zero_errors((2,)), tip_dist=_tips(5, 30, n=2)
    )
    assert np.array_equal(a, b) and a.all()


def test_a_training_contact_margin_loosens_only_training_episodes():
    """``EnvConfig.train_contact_margin_m``: the margin of the missing-contact rule in training episodes; the
    test thresholds (evaluation) keep the suite's 10 mm, and the training factor does not scale it."""
    from dataclasses import replace

    from dexfuture.sim.env.config import EnvConfig

    assert FailureThresholds.train().contact_lost_m == FailureThresholds.test().contact_lost_m == CONTACT_LOST_M
    loose = EpisodeMetrics(1, replace(FailureThresholds.train(), contact_lost_m=0.03))
    strict = EpisodeMetrics(1, FailureThresholds.train())
    for m in (loose, strict):
        for _ in range(GRACE_STEPS):
            m.update(zero_errors((1,)))
    failed = {"loose": False, "strict": False}
    for _ in range(5):  # 25 mm from the surface where the demo touches at 5: 20 mm further
        failed["loose"] |= bool(loose.update(zero_errors((1,)), tip_dist=_tips(5, 25))[0])
        failed["strict"] |= bool(strict.update(zero_errors((1,)), tip_dist=_tips(5, 25))[0])
    assert failed == {"loose": False, "strict": True}
    with pytest.raises(ValueError, match="train_contact_margin_m"):
        EnvConfig(train_contact_margin_m=-0.01)
