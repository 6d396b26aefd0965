"""Body registry: content-hash bodies, per-component versions, pinning, boundaries, configurations."""

import json
import sqlite3

import numpy as np
import pytest

from knowbody_jax.body.revision import applicable, interval_evaluator
from knowbody_jax.store import (
    Body,
    BodyComponent,
    ConfigurationMismatch,
    EpisodeOpen,
    Knowledge,
    NoPublishedBody,
    Provenance,
    Registry,
    RegistryError,
    Rule,
    Store,
    canonical_json,
    config_id_of,
    decode_field,
    encode_array,
    verify_store,
)


def _C(camera_mode="hd720", installation="rig_a"):
    return BodyComponent("C", {"installation_id": installation, "chain": "fr3_dh_craig",
                               "cameras": {"wrist": {"mode": camera_mode, "fov_deg": [90, 60]}}},
                         Provenance("declared_hardware", note="FR3 DH, ZED Mini"))


def _body(camera_mode="hd720", tip_z=0.15, a_x=-1.0, installation="rig_a", r_cfg=None):
    C = _C(camera_mode, installation)
    cfg = config_id_of(C) if r_cfg is None else r_cfg
    G = BodyComponent("G", {"fingertip": {"r_ee": encode_array(np.array([0.0, 0.0, tip_z], np.float64)),
                                          "envelope": [0.002, 0.002, 0.004], "frame": "ee", "unit": "m"}},
                      Provenance("independent_measurement", source_ids=("ev_a", "ev_b", "ev_c")))
    R = BodyComponent("R", {"a": [a_x, 0.0, 0.0], "b": [0.0, -1.0, 0.0], "c": [0.0, 0.0, 1.0],
                            "U": encode_array(np.eye(3, dtype=np.float32))},
                      Provenance("seed_trajectory", source_ids=("ev_seed",)), bound_config=cfg)
    D = BodyComponent("D", {"xi_box": [[-0.4, -0.3], [0.4, 0.3]], "d_max_m": 0.05},
                      Provenance("seed_trajectory", source_ids=("ev_seed",)), bound_config=cfg)
    V = BodyComponent("V", {"reports": []}, Provenance("seed_trajectory"))
    return Body(C, G, R, D, V)


@pytest.fixture
def reg(tmp_path):
    r = Registry.open(tmp_path / "registry.sqlite", create=True)
    yield r
    r.close()


def test_body_id_is_a_content_hash_with_per_component_versions():
    b0, b0_again = _body(), _body()
    assert b0.body_id == b0_again.body_id and b0.body_id.startswith("body_")
    back = Body.from_json(json.loads(canonical_json(b0.to_json())))
    assert back == b0 and back.body_id == b0.body_id
    b1 = _body(tip_z=0.152)
    assert b1.body_id != b0.body_id
    assert b1.changed_components(b0) == ("G",)  # only the revised component gets a new version
    v0, v1 = b0.component_versions, b1.component_versions
    assert all(v0[n] == v1[n] for n in "CRDV") and v0["G"] != v1["G"]
    assert decode_field(b0.G.data["fingertip"]["r_ee"]).dtype == np.float64
    assert b0.R.get("U").dtype == np.float32
    assert b0.provenance["R"].kind == "seed_trajectory" and b0.provenance["C"].kind == "declared_hardware"
    with pytest.raises(ValueError, match="provenance kind"):
        Provenance("vlm_guess")


def test_a_body_published_during_an_episode_is_not_seen_by_it(reg, tmp_path):
    b0, b1 = _body(), _body(a_x=-1.1)
    reg.publish(b0, note="B0")
    pin1 = reg.begin_episode("ep1")
    assert pin1.body_id == b0.body_id
    with pytest.raises(EpisodeOpen):
        reg.publish(b1)
    cid = reg.submit_body_candidate(b1, {"passed": True, "report_id": "val_1"})
    assert reg.head()[0] == b0.body_id and reg.pin("ep1").body_id == b0.body_id
    assert reg.begin_episode("ep1") == pin1  # a continuation keeps the snapshot
    reg.close()
    reg2 = Registry.open(tmp_path / "registry.sqlite")  # a process restart mid-episode
    assert reg2.pin("ep1") == pin1 and reg2.episode_body("ep1") == b0
    rep = reg2.end_episode("ep1")
    assert rep.published == (cid,) and rep.published_body_id == b1.body_id and rep.changed_components == ("R",)
    assert reg2.pin("ep1").body_id == b0.body_id and not reg2.pin("ep1").is_open
    pin2 = reg2.begin_episode("ep2")
    assert pin2.body_id == b1.body_id and pin2.component_versions == b1.component_versions
    with pytest.raises(RegistryError, match="cannot be reopened"):
        reg2.begin_episode("ep1")
    with pytest.raises(EpisodeOpen):
        reg2.begin_episode("ep3")
    reg2.close()


def test_only_passing_candidates_with_the_current_parent_publish(reg):
    b0, b1, b2, b3 = _body(), _body(a_x=-1.1), _body(a_x=-1.2), _body(tip_z=0.16)
    with pytest.raises(NoPublishedBody):
        reg.begin_episode("ep1")
    reg.publish(b0)
    reg.begin_episode("ep1")
    c_fail = reg.submit_body_candidate(b3, {"passed": False, "report_id": "val_f"})
    c1 = reg.submit_body_candidate(b1, {"passed": True})
    c2 = reg.submit_body_candidate(b2, {"passed": True})  # same parent b0: loses to c1
    with pytest.raises(ValueError, match="passed"):
        reg.submit_body_candidate(b2, {"ok": True})
    rep = reg.end_episode("ep1")
    assert rep.rejected == (c_fail,) and rep.published == (c1,) and rep.superseded == (c2,)
    assert reg.head()[0] == b1.body_id
    st = {c["candidate_id"]: c["status"] for c in reg.candidates()}
    assert st == {c_fail: "rejected", c1: "published", c2: "superseded"}
    # nothing pending: the next boundary publishes nothing new
    reg.begin_episode("ep2")
    rep2 = reg.end_episode("ep2")
    assert rep2.published_body_id is None and reg.head()[0] == b1.body_id


def test_a_new_camera_mode_is_a_new_configuration_never_a_transform(reg):
    b0 = _body()
    reg.publish(b0)
    reg.begin_episode("ep1")
    reg.end_episode("ep1")
    cfg0 = b0.config_id
    # the old response R was fitted under cfg0: it cannot enter a body of the new configuration
    with pytest.raises(ConfigurationMismatch, match="own R"):
        Body(_C("vga"), b0.G, b0.R, b0.D, b0.V)
    b_new = _body(camera_mode="vga")
    assert b_new.config_id != cfg0 and b_new.G == b0.G  # permanent finger geometry carries over
    assert _body(installation="rig_b").config_id not in (cfg0, b_new.config_id)
    reg.publish(b_new, note="camera mode change")
    pin2 = reg.begin_episode("ep2")
    assert pin2.config_id == b_new.config_id
    assert reg.pin("ep1").config_id == cfg0  # the old episode's observations keep their configuration
    assert reg.configurations() == [cfg0, b_new.config_id]
    # a rule learned under the old configuration is not eligible under the new one
    rule = Rule("push_gap", "h", cfg0, {"G": b0.G.version}, ({"name": "c", "op": "<", "threshold": 0.01},))
    a = applicable(rule, pin2.config_id, pin2.component_versions, interval_evaluator({"h": (0.0, 0.001)}))
    assert a.verdict == "ineligible" and "configuration mismatch" in a.reason


def test_rules_withheld_immediately_and_published_at_the_boundary(reg):
    b0 = _body()
    r_g = Rule("push_gap", "h", b0.config_id, {"G": b0.G.version}, ({"name": "c", "op": "<", "threshold": 0.01},))
    r_r = Rule("dir_ok", "xi", b0.config_id, {"R": b0.R.version})
    reg.publish(b0, Knowledge.of([r_g, r_r]))
    pin = reg.begin_episode("ep1")
    reg.withhold_rule("dir_ok", "direction error 14 deg at ev_5")
    k_ep = reg.episode_knowledge("ep1")
    assert k_ep.get("dir_ok").status.value == "withheld"  # visible at once in this episode
    assert reg.pin("ep1").knowledge_id == pin.knowledge_id  # but the pin itself is unchanged
    new_rule = Rule("grip_slip", "width", b0.config_id, {"G": b0.G.version})
    c_rule = reg.submit_rule_candidate(new_rule, {"passed": True})
    assert "grip_slip" not in reg.episode_knowledge("ep1")
    b1 = _body(tip_z=0.153)  # G revised
    reg.submit_body_candidate(b1, {"passed": True})
    rep = reg.end_episode("ep1")
    assert c_rule in rep.published and rep.changed_components == ("G",)
    assert set(rep.rules_needing_revalidation) == {"push_gap", "grip_slip"}  # eq:dependency; dir_ok is withheld
    k1 = reg.published_knowledge()
    assert k1.get("dir_ok").status.value == "withheld" and "grip_slip" in k1
    pin2 = reg.begin_episode("ep2")
    sel = reg.episode_knowledge("ep2").select(pin2.config_id, pin2.component_versions,
                                              interval_evaluator({"h": (0.0, 0.001)}))
    reasons = {a.rule_id: a.reason for a in sel.ineligible}
    assert set(reasons) == {"push_gap", "grip_slip", "dir_ok"}
    assert "body dependency changed" in reasons["push_gap"] and "withheld" in reasons["dir_ok"]


def test_registry_tampering_is_detected_on_open(tmp_path):
    path = tmp_path / "registry.sqlite"
    with Registry.open(path, create=True) as reg:
        b0 = _body()
        reg.publish(b0)
    conn = sqlite3.connect(str(path))
    snap = json.loads(conn.execute("SELECT snapshot_json FROM bodies").fetchone()[0])
    snap["G"]["data"]["fingertip"]["envelope"] = [0.2, 0.2, 0.2]
    conn.execute("UPDATE bodies SET snapshot_json=?", (canonical_json(snap),))
    conn.commit()
    conn.close()
    with pytest.raises(RegistryError, match=b0.body_id):
        Registry.open(path)


def test_store_holds_bodies_with_blob_arrays_and_verifies_them(tmp_path):
    root = tmp_path / "store"
    with Store.create(root) as st_:
        big = np.random.default_rng(0).random((64, 3)).astype(np.float32)
        b0 = _body()
        b0 = b0.replace(BodyComponent("R", dict(b0.R.data, samples=st_.registry.put_array(big)),
                                      b0.R.provenance, bound_config=b0.config_id))
        st_.registry.publish(b0)
        assert np.array_equal(st_.registry.published_body().R.get("samples", st_.blobs), big)
        ref = b0.blob_refs()[0]
    assert verify_store(root).ok
    (root / "blobs" / ref["sha256"][:2] / ref["sha256"]).unlink()
    rep = verify_store(root)
    assert not rep.ok and "registry" in rep.message and "missing" in rep.message
