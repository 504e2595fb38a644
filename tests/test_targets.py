"""900-D target layout (DESIGN §5), TargetBuilder, Reference containers and horizon interpolation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexfuture import targets as T
from dexfuture.sim.hands import get_hand
from dexfuture.targets import (
    HAND_TARGET_DIM,
    TARGET_DIM,
    TARGET_FIELDS,
    LiveState,
    Reference,
    TargetBuilder,
    interpolate_references,
    join_target,
    split_target,
    target_slice,
)

# DESIGN §5 table: offset → (field, dim), per hand.
DESIGN_TABLE = [
    (0, "delta_wrist_pos", 3),
    (3, "wrist_lin_vel", 3),
    (6, "delta_wrist_lin_vel", 3),
    (9, "wrist_quat", 4),
    (13, "delta_wrist_quat", 4),
    (17, "wrist_ang_vel", 3),
    (20, "delta_wrist_ang_vel", 3),
    (23, "delta_link_pos", 81),
    (104, "link_vel", 81),
    (185, "delta_link_vel", 81),
    (266, "delta_entity_pos", 3),
    (269, "entity_lin_vel", 3),
    (272, "delta_entity_lin_vel", 3),
    (275, "entity_quat", 4),
    (279, "delta_entity_quat", 4),
    (283, "entity_ang_vel", 3),
    (286, "delta_entity_ang_vel", 3),
    (289, "entity_link_dist", 28),
    (317, "tip_entity_dist", 5),
    (322, "entity_bps", 128),
]


def random_state(rng: np.random.Generator, batch: tuple[int, ...] = (), cls=Reference):
    """A random (Reference or LiveState) with unit quaternions, batch ``batch``."""
    data = {}
    for name, trail in cls.field_shapes().items():
        arr = rng.normal(size=batch + trail)
        if name.endswith("_quat"):
            arr /= np.linalg.norm(arr, axis=-1, keepdims=True)
        if name == "tip_entity_dist":
            arr = np.abs(arr)
        data[name] = arr
    return cls(**data)


@pytest.fixture(scope="module")
def builder() -> TargetBuilder:
    return TargetBuilder(get_hand("mano", "right"), get_hand("mano", "left"))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


# -- layout ------------------------------------------------------------------------------------------


def test_layout_matches_design_table():
    assert [(n, d) for _, n, d in DESIGN_TABLE] == list(TARGET_FIELDS)
    assert HAND_TARGET_DIM == 450 and TARGET_DIM == 900
    assert sum(d for _, d in TARGET_FIELDS) == 450
    for off, name, dim in DESIGN_TABLE:
        assert T.TARGET_OFFSETS[name] == off
        assert target_slice(name, 0) == slice(off, off + dim)
        assert target_slice(name, "right") == slice(off, off + dim)
        assert target_slice(name, 1) == slice(450 + off, 450 + off + dim)
        assert target_slice(name, "left") == slice(450 + off, 450 + off + dim)
    # blocks tile [0, 900) without gaps, right hand then left
    edges = sorted((target_slice(n, h).start, target_slice(n, h).stop) for h in (0, 1) for n, _ in TARGET_FIELDS)
    assert edges[0][0] == 0 and edges[-1][1] == 900
    assert all(a[1] == b[0] for a, b in zip(edges, edges[1:], strict=False))
    assert target_slice("entity_bps", 1).stop == 900


def test_target_slice_rejects_bad_args():
    with pytest.raises(KeyError):
        target_slice("nope")
    with pytest.raises(ValueError):
        target_slice("wrist_quat", 2)
    with pytest.raises(ValueError):
        target_slice("wrist_quat", "middle")


def test_builder_rejects_wrong_hands():
    r, lh = get_hand("mano", "right"), get_hand("mano", "left")
    with pytest.raises(ValueError):
        TargetBuilder(lh, r)


# -- hand-made example -------------------------------------------------------------------------------


def _handmade_pair():
    """Reference/live pair where several target entries are easy to compute by hand."""
    z = np.zeros
    ident = np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
    link_ref = np.arange(2 * 28 * 3, dtype=float).reshape(2, 28, 3) * 0.001
    link_cur = link_ref.copy()
    link_cur[0, 5] += [0.01, 0.0, 0.0]  # right index tip 1 cm short in x
    link_cur[1, 27] += [0.0, 0.0, -0.02]  # left thumb tip
    ref_wrist_quat = ident.copy()
    ref_wrist_quat[0] = Rotation.from_euler("z", 90, degrees=True).as_quat()
    ref = Reference(
        wrist_pos=np.array([[0.1, 0.2, 0.3], [-0.1, 0.2, 0.3]]),
        wrist_quat=ref_wrist_quat,
        wrist_lin_vel=np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]),
        wrist_ang_vel=np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 0.0]]),
        link_pos=link_ref,
        link_vel=np.ones((2, 28, 3)),
        entity_pos=np.array([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]),
        entity_quat=ident.copy(),
        entity_lin_vel=z((2, 3)),
        entity_ang_vel=z((2, 3)),
        tip_entity_dist=np.array([[0.01, 0.02, 0.03, 0.04, 0.05], [0.1, 0.2, 0.3, 0.4, 0.5]]),
        joint_pos=z((2, 22)),
    )
    cur_entity_quat = ident.copy()
    cur_entity_quat[1] = Rotation.from_euler("x", 30, degrees=True).as_quat()
    live = LiveState(
        wrist_pos=np.array([[0.1, 0.2, 0.25], [0.0, 0.0, 0.0]]),
        wrist_quat=ident.copy(),
        wrist_lin_vel=z((2, 3)),
        wrist_ang_vel=z((2, 3)),
        link_pos=link_cur,
        link_vel=np.full((2, 28, 3), 0.5),
        entity_pos=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
        entity_quat=cur_entity_quat,
        entity_lin_vel=np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]),
        entity_ang_vel=z((2, 3)),
    )
    bps = np.stack([np.linspace(0, 1, 128), np.linspace(1, 2, 128)])
    return ref, live, bps


def test_build_handmade_entries(builder):
    ref, live, bps = _handmade_pair()
    tgt = builder.build(ref, live, bps)
    assert tgt.shape == (900,) and tgt.dtype == np.float32

    def get(name, hand):
        return tgt[target_slice(name, hand)]

    np.testing.assert_allclose(get("delta_wrist_pos", 0), [0.0, 0.0, 0.05], atol=1e-7)
    np.testing.assert_allclose(get("delta_wrist_pos", 1), [-0.1, 0.2, 0.3], atol=1e-7)
    np.testing.assert_allclose(get("wrist_lin_vel", 1), [0.0, 2.0, 0.0])
    np.testing.assert_allclose(get("delta_wrist_lin_vel", 0), [1.0, 0.0, 0.0])
    # ref wrist rotated +90° about z, live at identity: Δq = cur ⊗ ref⁻¹ = rotation of −90° about z
    s = np.sqrt(0.5)
    np.testing.assert_allclose(get("wrist_quat", 0), [0.0, 0.0, s, s], atol=1e-7)
    np.testing.assert_allclose(get("delta_wrist_quat", 0), [0.0, 0.0, -s, s], atol=1e-7)
    np.testing.assert_allclose(get("delta_wrist_quat", 1), [0.0, 0.0, 0.0, 1.0], atol=1e-7)
    np.testing.assert_allclose(get("delta_wrist_ang_vel", 0), [0.0, 0.0, 3.0])
    # Δ link pos: link k occupies entries 3(k−1) .. 3(k−1)+2 of the 81-block
    dl = get("delta_link_pos", 0).reshape(27, 3)
    np.testing.assert_allclose(dl[5 - 1], [-0.01, 0.0, 0.0], atol=1e-7)
    assert np.count_nonzero(np.abs(dl) > 1e-9) == 1
    np.testing.assert_allclose(get("delta_link_pos", 1).reshape(27, 3)[27 - 1], [0.0, 0.0, 0.02], atol=1e-7)
    np.testing.assert_allclose(get("link_vel", 0), 1.0)
    np.testing.assert_allclose(get("delta_link_vel", 1), 0.5)
    # entity terms (right: tool, left: object)
    np.testing.assert_allclose(get("delta_entity_pos", 0), [0.5, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(get("delta_entity_pos", 1), [0.0, 0.5, -1.0], atol=1e-7)
    np.testing.assert_allclose(get("delta_entity_lin_vel", 0), [0.0, 0.0, 1.0])
    c, sn = np.cos(np.deg2rad(15)), np.sin(np.deg2rad(15))
    np.testing.assert_allclose(get("delta_entity_quat", 1), [sn, 0.0, 0.0, c], atol=1e-7)
    np.testing.assert_allclose(get("entity_quat", 0), [0.0, 0.0, 0.0, 1.0])
    # obj→link distances use the *current* entity and link positions, all 28 links
    d_right = get("entity_link_dist", 0)
    assert d_right.shape == (28,)
    np.testing.assert_allclose(d_right[0], np.linalg.norm(live.link_pos[0, 0]), rtol=1e-6)
    np.testing.assert_allclose(d_right[5], np.linalg.norm(live.link_pos[0, 5]), rtol=1e-6)
    np.testing.assert_allclose(
        get("entity_link_dist", 1), np.linalg.norm(live.link_pos[1] - [0.0, 0.0, 1.0], axis=-1), rtol=1e-6
    )
    # copied terms
    np.testing.assert_allclose(get("tip_entity_dist", 0), [0.01, 0.02, 0.03, 0.04, 0.05], rtol=1e-6)
    np.testing.assert_allclose(get("tip_entity_dist", 1), [0.1, 0.2, 0.3, 0.4, 0.5], rtol=1e-6)
    np.testing.assert_array_equal(get("entity_bps", 0), bps[0].astype(np.float32))
    np.testing.assert_array_equal(get("entity_bps", 1), bps[1].astype(np.float32))


def test_delta_quat_convention_and_sign(builder, rng):
    """Δq = cur ⊗ ref⁻¹, normalised, w ≥ 0, whatever the input signs and norms."""
    ref = random_state(rng, (50,))
    live = random_state(np.random.default_rng(1), (50,), LiveState)
    live_scaled = live.map(lambda a: a).to_dict()
    live_scaled["wrist_quat"] = -2.0 * live.wrist_quat  # same rotation, other sign and norm
    tgt = builder.build(ref, live, np.zeros((2, 128)))
    tgt2 = builder.build(ref, LiveState.from_dict(live_scaled), np.zeros((2, 128)))
    np.testing.assert_allclose(tgt, tgt2, atol=1e-6)
    blocks = split_target(tgt)
    for name in ("wrist_quat", "delta_wrist_quat", "entity_quat", "delta_entity_quat"):
        q = blocks[name]
        assert np.all(q[..., 3] >= 0)
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)
    expect = (
        Rotation.from_quat(live.wrist_quat.reshape(-1, 4)) * Rotation.from_quat(ref.wrist_quat.reshape(-1, 4)).inv()
    )
    np.testing.assert_allclose(blocks["delta_wrist_quat"].reshape(-1, 4), expect.as_quat(canonical=True), atol=1e-6)


def test_identical_ref_and_live_gives_zero_deltas(builder, rng):
    ref = random_state(rng, (4,))
    tgt = builder.build(ref, ref, rng.normal(size=(4, 2, 128)))
    blocks = split_target(tgt)
    for name, _ in TARGET_FIELDS:
        if name.startswith("delta_") and not name.endswith("_quat"):
            np.testing.assert_allclose(blocks[name], 0.0, atol=1e-7, err_msg=name)
    for name in ("delta_wrist_quat", "delta_entity_quat"):
        np.testing.assert_allclose(blocks[name], np.broadcast_to([0, 0, 0, 1.0], (4, 2, 4)), atol=1e-6)
    np.testing.assert_allclose(blocks["link_vel"], ref.link_vel[..., 1:, :], rtol=1e-6)


@pytest.mark.parametrize("batch", [(), (6,), (3, 5)])
def test_batched_shapes_match_per_sample(builder, rng, batch):
    ref = random_state(rng, batch)
    live = random_state(np.random.default_rng(2), batch, LiveState)
    bps = rng.normal(size=(2, 128))  # constant, broadcast over the batch
    tgt = builder.build(ref, live, bps)
    assert tgt.shape == batch + (900,) and tgt.dtype == np.float32
    for idx in np.ndindex(*batch):
        if not batch:
            break
        one = builder.build(ref.index(idx), live[idx], bps)
        np.testing.assert_allclose(tgt[idx], one, rtol=1e-6, atol=1e-7)


def test_live_broadcasts_against_reference_batch(builder, rng):
    """Reference windows (N, T) against one live state per env (N, 1)."""
    ref = random_state(rng, (3, 4))
    live = random_state(rng, (3,), LiveState)
    live_b = live.map(lambda a: a[:, None])
    tgt = builder.build(ref, live_b, np.zeros((2, 128)))
    assert tgt.shape == (3, 4, 900)
    np.testing.assert_allclose(tgt[1, 2], builder.build(ref[1, 2], live[1], np.zeros((2, 128))), atol=1e-7)


def test_split_target_round_trip(rng):
    vec = rng.normal(size=(3, 2, 900)).astype(np.float32)
    blocks = split_target(vec)
    assert blocks["delta_link_pos"].shape == (3, 2, 2, 27, 3)
    assert blocks["entity_bps"].shape == (3, 2, 2, 128)
    assert blocks["wrist_quat"].shape == (3, 2, 2, 4)
    np.testing.assert_array_equal(blocks["entity_link_dist"][..., 1, :], vec[..., target_slice("entity_link_dist", 1)])
    np.testing.assert_array_equal(join_target(blocks), vec)
    assert np.shares_memory(blocks["delta_link_pos"], vec)
    with pytest.raises(ValueError):
        split_target(vec[..., :899])


# -- containers --------------------------------------------------------------------------------------


def test_reference_fields_dict_and_frames(rng):
    assert Reference.fields()[-2:] == ("tip_entity_dist", "joint_pos")
    assert "tip_entity_dist" not in LiveState.fields()
    assert set(Reference.fields()) - set(LiveState.fields()) == {"tip_entity_dist", "joint_pos"}
    ref = random_state(rng, (7,))
    again = Reference.from_dict({**ref.to_dict(), "extra": 1})
    for name in Reference.fields():
        np.testing.assert_array_equal(getattr(again, name), getattr(ref, name))

    # dataset frames: entity fields per slot (E = 3: tool, object, spare)
    frames = {k: v for k, v in ref.to_dict().items()}
    for name in T.ENTITY_FIELDS:
        d = frames[name].shape[-1]
        frames[name] = rng.normal(size=(7, 3, d))
    r = Reference.from_frames(frames)
    np.testing.assert_array_equal(r.entity_pos[:, 0], frames["entity_pos"][:, 0])
    np.testing.assert_array_equal(r.entity_pos[:, 1], frames["entity_pos"][:, 1])
    swapped = LiveState.from_frames(frames, entity_of_hand=(2, 0))
    np.testing.assert_array_equal(swapped.entity_quat[:, 0], frames["entity_quat"][:, 2])
    np.testing.assert_array_equal(swapped.entity_quat[:, 1], frames["entity_quat"][:, 0])
    np.testing.assert_array_equal(swapped.link_pos, frames["link_pos"])
    with pytest.raises(KeyError):
        Reference.from_frames({k: v for k, v in frames.items() if k != "tip_entity_dist"})


def test_reference_index_stack_and_validation(rng):
    items = [random_state(np.random.default_rng(i), (4,)) for i in range(3)]
    st = Reference.stack(items)
    assert st.batch_shape == (3, 4)
    assert st.link_pos.shape == (3, 4, 2, 28, 3)
    np.testing.assert_array_equal(st[1].wrist_pos, items[1].wrist_pos)
    col = st.index((slice(None), 2))
    assert col.batch_shape == (3,)
    for i in range(3):
        np.testing.assert_array_equal(col.tip_entity_dist[i], items[i].tip_entity_dist[2])
    st1 = Reference.stack(items, axis=1)
    assert st1.batch_shape == (4, 3)
    with pytest.raises(ValueError):
        Reference.stack(items, axis=3)
    bad = items[0].to_dict()
    bad["link_pos"] = np.zeros((4, 2, 27, 3))
    with pytest.raises(ValueError, match="link_pos"):
        Reference.from_dict(bad)
    bad = items[0].to_dict()
    bad["wrist_pos"] = np.zeros((5, 2, 3))
    with pytest.raises(ValueError, match="batch shape"):
        Reference.from_dict(bad)


# -- interpolation -----------------------------------------------------------------------------------


def _two_horizon_refs():
    a = random_state(np.random.default_rng(10), (2,))
    b = random_state(np.random.default_rng(11), (2,))
    qa = Rotation.from_euler("z", [[10], [20]], degrees=True).as_quat()
    qb = Rotation.from_euler("z", [[50], [100]], degrees=True).as_quat()
    da, db = a.to_dict(), b.to_dict()
    da["wrist_quat"] = np.stack([qa, qa])  # batch 2 (envs) × 2 hands
    db["wrist_quat"] = -np.stack([qb, qb])  # other sign: slerp must take the short arc
    a, b = Reference(**da), Reference(**db)
    return Reference.stack([a, b]), a, b


def test_interpolate_midpoint_linear_and_slerp():
    refs, a, b = _two_horizon_refs()
    mid = interpolate_references(refs, [0, 4], 2)
    assert mid.batch_shape == (2,)
    for name in Reference.fields():
        if name.endswith("_quat"):
            continue
        np.testing.assert_allclose(getattr(mid, name), 0.5 * (getattr(a, name) + getattr(b, name)), atol=1e-12)
    expect = Rotation.from_euler("z", [[30], [60]], degrees=True).as_quat()
    got = mid.wrist_quat[0]
    np.testing.assert_allclose(np.abs(np.sum(got * expect, axis=-1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(mid.entity_quat, axis=-1), 1.0, atol=1e-12)


def test_interpolate_exact_horizons_and_clamping():
    refs, a, b = _two_horizon_refs()
    for delta, want in ((0, a), (4, b), (-3, a), (99, b)):
        out = interpolate_references(refs, np.array([0, 4]), delta)
        np.testing.assert_allclose(out.link_pos, want.link_pos, atol=1e-12)
        np.testing.assert_allclose(np.abs(np.sum(out.wrist_quat * want.wrist_quat, -1)), 1.0, atol=1e-12)


def test_interpolate_sparse_horizon_set_and_per_env_delta(rng):
    horizons = np.arange(0, 17, 2)
    m = len(horizons)
    refs = Reference.stack([random_state(np.random.default_rng(i), (3,)) for i in range(m)])
    # vectors linear in the horizon → interpolation recovers the line exactly
    line = refs.to_dict()
    slope = rng.normal(size=(3, 2, 28, 3))
    line["link_pos"] = horizons[:, None, None, None, None] * slope
    refs = Reference.from_dict(line)
    for delta in (0, 1, 3.5, 7, 15, 16):
        out = interpolate_references(refs, horizons, delta)
        np.testing.assert_allclose(out.link_pos, delta * slope, atol=1e-12)
    deltas = np.array([1.0, 9.0, 20.0])  # per env; the last is clamped to 16
    out = interpolate_references(refs, horizons, deltas)
    for env, d in enumerate((1.0, 9.0, 16.0)):
        np.testing.assert_allclose(out.link_pos[env], d * slope[env], atol=1e-12)
        single = interpolate_references(refs.index((slice(None), env)), horizons, d)
        np.testing.assert_allclose(out.wrist_quat[env], single.wrist_quat, atol=1e-12)
    with pytest.raises(ValueError):
        interpolate_references(refs, horizons[::-1], 1)
    with pytest.raises(ValueError):
        interpolate_references(refs, horizons[:-1], 1)


# -- every block against its definition, with link- and hand-varying values ---------------------------


def _canon(q):
    q = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def test_every_block_matches_its_definition_per_link_and_hand(builder):
    """Random reference/live pair in which every link, hand and entity has its own values (the
    hand-made pair gives all links one velocity, so an off-by-one link or a field read from the wrong
    state would pass there). Each entry is recomputed here one link / hand at a time: reference values
    come from the reference, deltas are ref − live, current-state terms from the live state."""
    ref = random_state(np.random.default_rng(21))
    live = random_state(np.random.default_rng(22), cls=LiveState)
    bps = np.random.default_rng(23).normal(size=(2, 128))
    tgt = builder.build(ref, live, bps).astype(np.float64)
    # no two links share a velocity or position (else an index shift could go unseen)
    for arr in (ref.link_vel, live.link_vel, ref.link_pos, live.link_pos):
        assert np.min(np.abs(np.diff(arr, axis=-2))) > 0

    def get(name, hand):
        return tgt[target_slice(name, hand)]

    for h in (0, 1):
        r = {k: np.asarray(v)[h] for k, v in ref.to_dict().items()}
        c = {k: np.asarray(v)[h] for k, v in live.to_dict().items()}
        expect = {
            "delta_wrist_pos": r["wrist_pos"] - c["wrist_pos"],
            "wrist_lin_vel": r["wrist_lin_vel"],
            "delta_wrist_lin_vel": r["wrist_lin_vel"] - c["wrist_lin_vel"],
            "wrist_quat": _canon(r["wrist_quat"]),
            "delta_wrist_quat": (
                Rotation.from_quat(c["wrist_quat"]) * Rotation.from_quat(r["wrist_quat"]).inv()
            ).as_quat(canonical=True),
            "wrist_ang_vel": r["wrist_ang_vel"],
            "delta_wrist_ang_vel": r["wrist_ang_vel"] - c["wrist_ang_vel"],
            "delta_link_pos": np.concatenate([r["link_pos"][k] - c["link_pos"][k] for k in range(1, 28)]),
            "link_vel": np.concatenate([r["link_vel"][k] for k in range(1, 28)]),
            "delta_link_vel": np.concatenate([r["link_vel"][k] - c["link_vel"][k] for k in range(1, 28)]),
            "delta_entity_pos": r["entity_pos"] - c["entity_pos"],
            "entity_lin_vel": r["entity_lin_vel"],
            "delta_entity_lin_vel": r["entity_lin_vel"] - c["entity_lin_vel"],
            "entity_quat": _canon(r["entity_quat"]),
            "delta_entity_quat": (
                Rotation.from_quat(c["entity_quat"]) * Rotation.from_quat(r["entity_quat"]).inv()
            ).as_quat(canonical=True),
            "entity_ang_vel": r["entity_ang_vel"],
            "delta_entity_ang_vel": r["entity_ang_vel"] - c["entity_ang_vel"],
            "entity_link_dist": np.array([np.linalg.norm(c["entity_pos"] - c["link_pos"][k]) for k in range(28)]),
            "tip_entity_dist": r["tip_entity_dist"],
            "entity_bps": bps[h],
        }
        assert set(expect) == {n for n, _ in TARGET_FIELDS}
        for name, value in expect.items():
            np.testing.assert_allclose(get(name, h), value, rtol=1e-5, atol=1e-6, err_msg=f"{name}, hand {h}")


def test_reference_terms_ignore_the_live_state_and_deltas_follow_it(builder):
    """Moving only the live state changes only deltas and current-state terms; moving only the
    reference leaves the current-state terms alone."""
    ref = random_state(np.random.default_rng(31))
    live = random_state(np.random.default_rng(32), cls=LiveState)
    other_live = random_state(np.random.default_rng(33), cls=LiveState)
    bps = np.zeros((2, 128))
    a = split_target(builder.build(ref, live, bps))
    b = split_target(builder.build(ref, other_live, bps))
    reference_only = ("wrist_lin_vel", "wrist_quat", "wrist_ang_vel", "link_vel", "entity_lin_vel",
                      "entity_quat", "entity_ang_vel", "tip_entity_dist", "entity_bps")  # fmt: skip
    for name, _ in TARGET_FIELDS:
        if name in reference_only:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        else:
            assert np.all(np.abs(a[name] - b[name]).reshape(2, -1).max(-1) > 1e-4), name
    other_ref = random_state(np.random.default_rng(34))
    c = split_target(builder.build(other_ref, live, bps))
    np.testing.assert_array_equal(a["entity_link_dist"], c["entity_link_dist"])


# -- the target without a reference (the "no target" row) ------------------------------------------


def test_current_state_and_reference_blocks_partition_the_target():
    current, reference = set(T.CURRENT_STATE_BLOCKS), set(T.REFERENCE_BLOCKS)
    assert not current & reference
    assert current | reference == {n for n, _ in TARGET_FIELDS}
    assert len(T.CURRENT_STATE_BLOCKS) + len(T.REFERENCE_BLOCKS) == len(TARGET_FIELDS)  # no block twice
    assert current == {"entity_link_dist", "entity_bps"}  # DESIGN §5: current state and constant


def test_current_state_blocks_do_not_read_the_reference_and_reference_blocks_do(builder):
    """The split is the builder's: changing the reference moves every reference block (both hands) and
    no current-state block."""
    live = random_state(np.random.default_rng(40), cls=LiveState)
    bps = np.random.default_rng(41).normal(size=(2, 128))
    a = split_target(builder.build(random_state(np.random.default_rng(42)), live, bps))
    b = split_target(builder.build(random_state(np.random.default_rng(43)), live, bps))
    for name in T.CURRENT_STATE_BLOCKS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    for name in T.REFERENCE_BLOCKS:
        assert np.all(np.abs(a[name] - b[name]).reshape(2, -1).max(-1) > 1e-4), name


@pytest.mark.parametrize("batch", [(), (5,)])
def test_build_current_is_the_current_state_of_build_with_every_reference_entry_zero(builder, batch):
    rng = np.random.default_rng(50)
    live = random_state(rng, batch, LiveState)
    bps = rng.normal(size=batch + (2, 128))
    without = builder.build_current(live, bps)
    assert without.shape == batch + (900,) and without.dtype == np.float32
    blocks = split_target(without)
    for seed in (51, 52):  # any reference: the same current-state entries
        full = split_target(builder.build(random_state(np.random.default_rng(seed), batch), live, bps))
        for name in T.CURRENT_STATE_BLOCKS:
            np.testing.assert_array_equal(blocks[name], full[name], err_msg=name)
    for name in T.REFERENCE_BLOCKS:  # zero, not the live values and not the identity quaternion
        assert not blocks[name].any(), name
    assert blocks["entity_link_dist"].min() > 0 and blocks["entity_bps"].any()
    # constant BPS (2, 128) broadcasts over the live state's batch, as in build()
    np.testing.assert_array_equal(
        builder.build_current(live, bps[(0,) * len(batch)]),
        builder.build_current(live, np.broadcast_to(bps[(0,) * len(batch)], bps.shape)),
    )
