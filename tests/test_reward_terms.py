"""Reward terms against hand-computed ``w · exp(−k · e)`` values (DESIGN §6).

The (weight, rate) table is written out here from DESIGN §6 rather than read from ``RewardConfig``, so a
changed default (a rate scaled, a weight moved to another term) fails the test instead of following it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dexfuture.metrics import ERROR_SHAPES
from dexfuture.sim.reward import RewardConfig, reward_terms
from dexfuture.targets import LiveState, Reference

# DESIGN §6: term → (w, k). Tips in TIP_ORDER (thumb, index, middle, ring, pinky) = errors["tip_err"][..., i].
DESIGN_TERMS: dict[str, tuple[float, float]] = {
    "wrist_pos": (0.1, 40.0),
    "wrist_rot": (0.6, 1.0),
    "tip_thumb": (0.9, 100.0),
    "tip_index": (0.8, 90.0),
    "tip_middle": (0.75, 80.0),
    "tip_ring": (0.6, 60.0),
    "tip_pinky": (0.6, 60.0),
    "level1": (0.5, 50.0),
    "level2": (0.3, 40.0),
    "entity_pos": (5.0, 80.0),
    "entity_rot": (1.0, 3.0),
    "wrist_vel": (0.1, 1.0),
    "wrist_ang_vel": (0.05, 1.0),
    "link_vel": (0.1, 1.0),
    "entity_vel": (0.1, 1.0),
    "entity_ang_vel": (0.1, 1.0),
    "finger_power": (0.5, 10.0),
    "wrist_power": (0.5, 2.0),
}
TIPS = ("thumb", "index", "middle", "ring", "pinky")


def _still_state(cls=LiveState, batch=(1,), **overrides):
    data = {name: np.zeros(batch + shape) for name, shape in cls.field_shapes().items()}
    data["wrist_quat"] = np.broadcast_to([0.0, 0.0, 0.0, 1.0], batch + (2, 4)).copy()
    data["entity_quat"] = data["wrist_quat"].copy()
    data.update(overrides)
    return cls(**data)


def _chosen_inputs():
    """One env (batch 1) with a different, hand-chosen error per term and per hand (k·e near 1, so a
    changed rate moves the term by a visible amount). Returns the reward_terms inputs and the per-hand
    error of every term, ``{term: (e_right, e_left)}``."""
    e = {k: np.zeros((1,) + s) for k, s in ERROR_SHAPES.items()}
    per_term: dict[str, tuple[float, float]] = {}

    def put(term, key, right, left, col=None):
        if col is None:
            e[key][0] = [right, left]
        else:
            e[key][0, :, col] = [right, left]
        per_term[term] = (right, left)

    put("wrist_pos", "wrist_pos_err", 0.01, 0.03)
    put("wrist_rot", "wrist_rot_err", 0.4, 1.1)
    for i, (finger, (r, l)) in enumerate(
        zip(TIPS, ((0.004, 0.012), (0.006, 0.015), (0.008, 0.002), (0.01, 0.02), (0.018, 0.005)))
    ):
        put(f"tip_{finger}", "tip_err", r, l, col=i)
    put("level1", "level1_err", 0.02, 0.007)
    put("level2", "level2_err", 0.015, 0.04)
    put("entity_pos", "entity_pos_err", 0.005, 0.02)
    put("entity_rot", "entity_rot_err", 0.1, 0.5)

    # velocity terms: mean absolute error over each hand's entries (3 for the wrist/entity, 28 × 3 links)
    live = _still_state()
    ref_wrist_vel = np.array([[[0.3, -0.6, 0.9], [0.0, 1.5, 0.0]]])  # MAE 0.6 / 0.5
    ref_wrist_ang = np.array([[[2.0, 0.0, -1.0], [0.0, 0.0, 0.6]]])  # MAE 1.0 / 0.2
    ref_link_vel = np.zeros((1, 2, 28, 3))
    ref_link_vel[0, 0] = np.linspace(-1.0, 1.0, 84).reshape(28, 3)  # link-varying
    ref_link_vel[0, 1, 7, 2] = 8.4  # one entry: MAE 0.1
    ref_ent_vel = np.array([[[0.0, 0.0, 0.75], [0.3, 0.3, 0.3]]])  # MAE 0.25 / 0.3
    ref_ent_ang = np.array([[[-3.0, 0.0, 0.0], [0.0, 0.9, -0.9]]])  # MAE 1.0 / 0.6
    ref = _still_state(
        Reference, wrist_lin_vel=ref_wrist_vel, wrist_ang_vel=ref_wrist_ang, link_vel=ref_link_vel,
        entity_lin_vel=ref_ent_vel, entity_ang_vel=ref_ent_ang,
    )  # fmt: skip
    per_term["wrist_vel"] = (0.6, 0.5)
    per_term["wrist_ang_vel"] = (1.0, 0.2)
    per_term["link_vel"] = (float(np.abs(ref_link_vel[0, 0]).mean()), 0.1)
    per_term["entity_vel"] = (0.25, 0.3)
    per_term["entity_ang_vel"] = (1.0, 0.6)
    finger_power = np.array([[0.05, 0.2]])  # W
    wrist_power = np.array([[0.3, 0.8]])
    per_term["finger_power"] = (0.05, 0.2)
    per_term["wrist_power"] = (0.3, 0.8)
    return (ref, live, e, finger_power, wrist_power), per_term


def test_design_table_is_the_default_reward_config():
    cfg = RewardConfig()
    got = {n: getattr(cfg, n) for n in ("wrist_pos", "wrist_rot", "level1", "level2", "entity_pos", "entity_rot",
                                        "wrist_vel", "wrist_ang_vel", "link_vel", "entity_vel", "entity_ang_vel",
                                        "finger_power", "wrist_power")}  # fmt: skip
    got.update({f"tip_{f}": cfg.tips[f] for f in TIPS})
    assert set(got) == set(DESIGN_TERMS)
    for name, (w, k) in DESIGN_TERMS.items():
        assert got[name] == (pytest.approx(w), pytest.approx(k)), name


def test_every_term_is_w_exp_minus_k_e_summed_over_both_hands():
    inputs, per_term = _chosen_inputs()
    terms = reward_terms(RewardConfig(), *inputs)
    assert set(terms) == set(DESIGN_TERMS)
    assert set(per_term) == set(DESIGN_TERMS)
    for name, (w, k) in DESIGN_TERMS.items():
        e_r, e_l = per_term[name]
        expect = w * math.exp(-k * e_r) + w * math.exp(-k * e_l)
        assert terms[name].shape == (1,), name
        assert terms[name][0] == pytest.approx(expect, rel=1e-9), name
        assert 0.0 < terms[name][0] < 2 * w, name  # a bonus, never a penalty, below its perfect value
    total = sum(t[0] for t in terms.values())
    expect_total = sum(w * (math.exp(-k * per_term[n][0]) + math.exp(-k * per_term[n][1]))
                       for n, (w, k) in DESIGN_TERMS.items())  # fmt: skip
    assert total == pytest.approx(expect_total, rel=1e-9)


def test_perfect_tracking_earns_the_maximum():
    """Zero errors, equal velocities, zero power: every term at its weight, both hands (2 · Σw = 25.2)."""
    zero = {k: np.zeros((3,) + s) for k, s in ERROR_SHAPES.items()}
    live = _still_state(batch=(3,))
    ref = _still_state(Reference, batch=(3,))
    terms = reward_terms(RewardConfig(), ref, live, zero, np.zeros((3, 2)), np.zeros((3, 2)))
    for name, (w, _) in DESIGN_TERMS.items():
        np.testing.assert_allclose(terms[name], 2 * w, err_msg=name)
    total = sum(terms.values())
    np.testing.assert_allclose(total, 25.2)
    assert RewardConfig().max_per_step == pytest.approx(25.2)


def test_terms_are_per_env_and_decrease_with_the_error():
    """Batch of 3 envs with growing entity error: the entity term falls per env, the others don't move."""
    e = {k: np.zeros((3,) + s) for k, s in ERROR_SHAPES.items()}
    e["entity_pos_err"][:, 1] = [0.0, 0.01, 0.05]
    live, ref = _still_state(batch=(3,)), _still_state(Reference, batch=(3,))
    terms = reward_terms(RewardConfig(), ref, live, e, np.zeros((3, 2)), np.zeros((3, 2)))
    w, k = DESIGN_TERMS["entity_pos"]
    np.testing.assert_allclose(terms["entity_pos"], w + w * np.exp(-k * np.array([0.0, 0.01, 0.05])))
    assert np.all(np.diff(terms["entity_pos"]) < 0)
    np.testing.assert_allclose(terms["wrist_pos"], 2 * DESIGN_TERMS["wrist_pos"][0])


def test_action_energy_term_is_minus_beta_times_squared_norm():
    """The paper's −β_E‖a‖² (per env, over all 56 action entries), present only when the action is passed."""
    zero = {k: np.zeros((2,) + s) for k, s in ERROR_SHAPES.items()}
    live, ref = _still_state(batch=(2,)), _still_state(Reference, batch=(2,))
    action = np.zeros((2, 56))
    action[0, 3] = 0.5
    action[1, [0, 10, 40]] = [1.0, -0.5, 0.25]
    terms = reward_terms(RewardConfig(action_l2=0.2), ref, live, zero, np.zeros((2, 2)), np.zeros((2, 2)), action)
    np.testing.assert_allclose(terms["action_l2"], [-0.2 * 0.25, -0.2 * (1.0 + 0.25 + 0.0625)])
    without = reward_terms(RewardConfig(action_l2=0.2), ref, live, zero, np.zeros((2, 2)), np.zeros((2, 2)))
    assert "action_l2" not in without
    assert RewardConfig().max_per_step == pytest.approx(25.2)  # a penalty: perfect tracking at a = 0 is unchanged


def test_contact_kept_term_penalises_only_the_contacts_the_reference_demands():
    """Per hand −w · mean over 5 tips of (1 − exp(−k · excess)); a tip counts only where the reference's is
    within CONTACT_REF_M of its entity, and only for being *further* than the reference's."""
    zero = {k: np.zeros((2,) + s) for k, s in ERROR_SHAPES.items()}
    live, ref = _still_state(batch=(2,)), _still_state(Reference, batch=(2,))
    ref_d = np.full((2, 2, 5), 0.05)  # nothing touches ...
    ref_d[0, 0, 1] = 0.002  # ... but env 0's right index and left thumb
    ref_d[0, 1, 0] = 0.0
    sim_d = ref_d.copy()
    sim_d[0, 0, 1] = 0.012  # 1 cm further than demanded
    sim_d[0, 1, 0] = 0.0  # held
    sim_d[1] = 0.2  # env 1: far from everything, none demanded
    cfg = RewardConfig(contact_kept=(3.0, 150.0))
    args = (ref, live, zero, np.zeros((2, 2)), np.zeros((2, 2)))
    terms = reward_terms(cfg, *args, tip_entity_dist=(ref_d, sim_d))
    np.testing.assert_allclose(terms["contact_kept"], [-3.0 * (1 - math.exp(-1.5)) / 5, 0.0])
    closer = sim_d.copy()
    closer[0, 0, 1] = 0.0  # nearer than the reference is not penalised
    assert reward_terms(cfg, *args, tip_entity_dist=(ref_d, closer))["contact_kept"].tolist() == [0.0, 0.0]
    assert "contact_kept" not in reward_terms(RewardConfig(), *args, tip_entity_dist=(ref_d, sim_d))  # off
    assert "contact_kept" not in reward_terms(cfg, *args)  # no distances, no term


def test_task_event_term_pays_w_per_step_of_the_condition():
    zero = {k: np.zeros((3,) + s) for k, s in ERROR_SHAPES.items()}
    live, ref = _still_state(batch=(3,)), _still_state(Reference, batch=(3,))
    args = (ref, live, zero, np.zeros((3, 2)), np.zeros((3, 2)))
    event = np.array([True, False, True])
    assert reward_terms(RewardConfig(task_event=2.0), *args, task_event=event)["task_event"].tolist() == [2, 0, 2]
    assert "task_event" not in reward_terms(RewardConfig(), *args, task_event=event)
    assert RewardConfig(contact_kept=(3.0, 150.0), task_event=2.0).max_per_step == RewardConfig().max_per_step
