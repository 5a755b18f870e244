"""Presets and dotted overrides: applied in order, checked against the defaults by name."""

import pytest

from learner.config import load


def test_presets_apply_left_to_right_and_overrides_last():
    config = load(["dreamerv3", "XS"], ["behavior.horizon=10", "world_model.lr=3e-4"])
    assert (config.algo, config.model.deter, config.model.units, config.model.cnn_depth) == \
        ("dreamerv3", 256, 256, 24)
    assert config.behavior.horizon == 10 and config.world_model.lr == 3e-4
    assert config.behavior.discount == 0.997 and config.model.unimix == 0.01
    assert load(["dreamerv2", "S"]).model.deter == 512
    assert load(["M"]).model.units == 640
    assert load(["dreamerv2", "p2e"]).world_model.recon_only is True
    assert load().to_dict()["model"]["stoch"] == 32


@pytest.mark.parametrize("presets,overrides,message", [
    (["nope"], [], "preset 'nope': unknown"),
    ([], ["behavior.horizn=3"], "behavior.horizn: unknown key"),
    ([], ["behavior.horizon=ten"], "behavior.horizon: expected int"),
    ([], ["model.norm=1"], "model.norm: expected bool"),
    ([], ["behavior.horizon=0"], "behavior.horizon: invalid value 0"),
    ([], ["algo=dreamerv9"], "algo: invalid value"),
    ([], ["model=3"], "model: expected a mapping"),
    ([], ["horizon"], "expected key=value"),
    ([], ["learner.publish_every=0"], "learner.publish_every: invalid value 0"),
    ([], ["learner.log_every=0"], "learner.log_every: invalid value 0"),
    ([], ["behavior.slow_critic_every=0"], "behavior.slow_critic_every: invalid value 0"),
    ([], ["device=gpu"], "device: invalid value 'gpu'"),
    ([], ["seed=-1"], "seed: invalid value -1"),
    ([], ["batch_size=16", "batch_length=50", "train_ratio=8", "run.max_lead=99"],
     "run.max_lead: 99 is below the 100 env steps one update needs"),
    # values torch or the update would only refuse later, inside a worker or the learner
    ([], ["world_model.lr=-1"], "world_model.lr: invalid value -1.0"),
    ([], ["behavior.actor_lr=0"], "behavior.actor_lr: invalid value 0.0"),
    ([], ["behavior.clip=-5"], "behavior.clip: invalid value -5.0"),
    ([], ["world_model.kl_balance=2"], "world_model.kl_balance: invalid value 2.0"),
    ([], ["world_model.kl_free=-1"], "world_model.kl_free: invalid value -1.0"),
    ([], ["behavior.entropy=-1"], "behavior.entropy: invalid value -1.0"),
    ([], ["l2.lam=-1"], "l2.lam: invalid value -1.0"),
    ([], ["train_ratio=.inf"], "train_ratio: invalid value inf"),
    ([], ["learner.prefetch=0"], "learner.prefetch: invalid value 0"),
    (["dreamerv2"], ["behavior.horizon=1"], r"behavior.horizon: invalid value 1 \(at least 1; 2 with"),
    ([], ["plan2explore.separate_policies=true"], "needs plan2explore.enabled=true"),
    ([], ["behavior.returns=Arrival"], r"choose from \['arrival', 'next'\]"),
    (["impala"], ["train_ratio=2"], "train_ratio: impala replays batch_size / fresh unrolls = 1"),
    (["clear"], ["impala.replay_fraction=0.3"], "impala.replay_fraction: 0.3 must split"),
    (["impala"], ["l2.enabled=true"], "l2.enabled: the Dreamer learner's; impala has none"),
    (["impala"], ["impala.queue_steps=1000"], "impala.queue_steps: 1000 cannot hold"),
    # 1368 holds max_lead + the chunks in transitions, not the steps of short unrolls
    (["minigrid3-cpu", "impala"], ["impala.queue_steps=1368"], "impala.queue_steps: 1368 cannot hold the 2720"),
    (["clear"], ["impala.rms_alpha=1"], "impala.rms_alpha: invalid value 1"),  # checked twice: both hold
    (["clear"], ["precision=bf16"], "precision: clear trains in float32"),
    (["clear", "minigrid3-cpu"], [], "preset 'minigrid3-cpu': sets algo dreamerv3 after preset 'clear'"),
])
def test_bad_settings_name_the_key(presets, overrides, message):
    with pytest.raises(ValueError, match=message):
        load(presets, overrides)


def test_a_snapshot_from_an_older_version_is_refused_naming_what_it_lacks():
    from learner.config import from_snapshot
    snapshot = load(["minigrid3-cpu"]).to_dict()
    assert from_snapshot(snapshot).to_dict() == snapshot
    del snapshot["behavior"]["critic_target"], snapshot["model"]["hidden"]
    with pytest.raises(ValueError, match=r"older version.*behavior.critic_target, model.hidden"):
        from_snapshot(snapshot)
    with pytest.raises(ValueError, match="expected a mapping"):
        from_snapshot("just a string")


def test_learner_threads_is_a_count_and_a_snapshot_without_it_keeps_the_old_threads():
    from cdreamer.report import SPEED_ONLY
    from learner.config import config_changes, from_snapshot
    assert load(["minigrid3-cpu"], ["run.learner_threads=2"]).run.learner_threads == 2
    for bad, message in (("-1", "run.learner_threads: invalid value -1"),
                         ("2147483648", r"invalid value 2147483648 \(0 to 256"),
                         ("1.5", "run.learner_threads: expected int, got 1.5")):
        with pytest.raises(ValueError, match=message):
            load(["minigrid3-cpu"], [f"run.learner_threads={bad}"])
    old = load(["minigrid3-cpu"]).to_dict()
    two = load(["minigrid3-cpu"], ["run.learner_threads=2"]).to_dict()
    assert config_changes(old, two, ignore=SPEED_ONLY) == []  # one method in a report
    del old["run"]["learner_threads"]  # saved before issue 18 added it
    assert from_snapshot(old).run.learner_threads == 0


def test_head_inputs_is_a_choice_and_a_snapshot_without_it_keeps_the_authors_heads():
    from learner.config import from_snapshot
    assert load(["minihack4-cpu"], ["world_model.head_inputs=deter"]).world_model.head_inputs == "deter"
    with pytest.raises(ValueError, match=r"world_model.head_inputs: invalid value 'stoch'.*'deter'"):
        load(["minihack4-cpu"], ["world_model.head_inputs=stoch"])
    old = load(["minigrid3-cpu"]).to_dict()
    del old["world_model"]["head_inputs"]  # saved before issue 19 added it
    assert from_snapshot(old).world_model.head_inputs == "deter_stoch"
