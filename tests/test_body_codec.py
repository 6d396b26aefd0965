"""body.codec / body.snapshot: store JSON <-> BodySnapshot round trips, the
snapshot as a pytree, the observation-record codec."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from knowbody_jax.body import codec, snapshot
from knowbody_jax.body.init import declared_body
from knowbody_jax.sim import control
from knowbody_jax.sim.tasks import TASKS
from knowbody_jax.store import Store
from knowbody_jax.store.canonical import canonical_json, normalize


@pytest.fixture(scope="module")
def model():
    return TASKS["bread_basket"].load_model()


@pytest.fixture(scope="module")
def body(model):
    return declared_body(model)


def test_chain_round_trip(model):
    enc = codec.encode_chain(control.chain_for(model))
    dec = codec.chain_from_component({"chain": normalize(enc)})
    assert canonical_json(codec.encode_chain(dec)) == canonical_json(enc)
    assert dec.joint_names == control.chain_for(model).joint_names


def test_response_round_trip_keeps_nan_stats_as_null(body):
    R = body.R.data  # the stored (normalized) JSON
    assert R["stats"]["holdout_residual_px"] is None  # a NaN statistic is stored as null
    model = codec.decode_response(R)
    assert np.isnan(float(model.stats.holdout_residual_px))
    again = codec.encode_response(model, codec.response_config_of(R))
    assert canonical_json(again) == canonical_json(R)
    # and once more through decode: the same arrays
    m2 = codec.decode_response(normalize(again))
    for a, b in zip(jax.tree_util.tree_leaves(model), jax.tree_util.tree_leaves(m2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_decode_body_gives_a_pytree_snapshot_of_every_component(body):
    snap = codec.decode_body(body)
    assert isinstance(snap, snapshot.BodySnapshot)
    assert snap.body_id == body.body_id and snap.versions == body.component_versions  # V
    assert snap.config_id == body.config_id and "wrist" in snap.cameras  # C
    tab = snap.parts["fingertip_center"]  # G, padded
    assert tab.openings.shape == (snapshot.PART_TABLE_SIZE,) and int(tab.valid.sum()) == 2
    assert snap.part_range["fingertip_center"] == (0.0, 0.085)
    assert int(snap.response.rank) == 3 and snap.excitation_rank == 3  # R, D
    np.testing.assert_allclose(snap.support_box, [0.1, 0.1, 0.9, 0.9])
    leaves, tree = jax.tree_util.tree_flatten(snap)
    back = jax.tree_util.tree_unflatten(tree, leaves)
    assert back.meta == snap.meta and back.body_id == snap.body_id
    n_traces = []

    @jax.jit
    def tip_sum(s):
        n_traces.append(1)
        return s.parts["fingertip_center"].r_ee.sum() + s.response.a.sum()

    v1 = tip_sum(snap)
    v2 = tip_sum(codec.decode_body(body))  # an equal snapshot: no retrace
    assert float(v1) == float(v2) and len(n_traces) == 1
    snap32 = codec.decode_body(body, dtype=jnp.float32)
    assert snap32.response.a.dtype == jnp.float32 and snap32.meta != snap.meta


def test_pad_table_refuses_too_many_entries():
    n = snapshot.PART_TABLE_SIZE + 1
    with pytest.raises(ValueError, match="PART_TABLE_SIZE"):
        snapshot.pad_table(np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3)), np.ones(n, bool))
    assert not bool(snapshot.empty_table().valid.any())


def test_observation_record_round_trip(model, tmp_path):
    import mujoco

    data = mujoco.MjData(model)
    TASKS["bread_basket"].reset(model, data, 0)
    obs = control.observe(model, data, None)
    obs["rgb"] = np.zeros((4, 6, 3), np.uint8)
    obs["depth"] = np.ones((4, 6), np.float32)
    content = codec.observation_content(obs, label="t")
    assert "rgb" not in content and "depth" not in content and content["image_size"] == [6, 4]
    with Store.open(tmp_path / "s", create=True) as s:
        rec = codec.record_observation(s.evidence, "ep", obs, "ep:o0", label="t")
        got = s.evidence.get(rec.record_id)
        assert canonical_json(got.content) == canonical_json(content)
        np.testing.assert_array_equal(np.asarray(got.content["R_base_flange"]), obs["R_t"])
        np.testing.assert_array_equal(s.evidence.load_blob(got, "wrist_depth"), obs["depth"])
        # encode(decode(encode)) is the same content
        assert canonical_json(codec.observation_content(got.content, label="t", image_size=(6, 4))) == \
            canonical_json(content)
