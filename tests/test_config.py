"""The split between what a rollout computes and how (`RolloutConfig` / `ExecutionConfig`), and
the run-level rules that follow from it: what a resumed run may change, what a result record's
fingerprint leaves out, and config files written before the execution settings moved."""
import dataclasses
import json
import pathlib

import pytest

from egp_jax import config as config_lib
from egp_jax import presets
from egp_jax.agent.rollout_config import ExecutionConfig, RolloutConfig
from egp_jax.errors import ConfigError
from egp_jax.training import train
from experiments.results import records

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_every_execution_setting_is_resumable_and_out_of_the_fingerprint():
    cfg = presets.get("synth")
    for field in dataclasses.fields(ExecutionConfig):
        path = f"rollout.execution.{field.name}"
        assert config_lib.covers(train.RESUMABLE_CHANGES, path), path
        assert config_lib.covers(records.FINGERPRINT_SKIP, path), path
    changed = dataclasses.replace(cfg, rollout=cfg.rollout.executed(early_exit=False, remat_decisions=True,
                                                                    capacity_chunks=2, compaction=True))
    assert records.fingerprint(changed) == records.fingerprint(cfg)
    assert train.config_differences(cfg, changed) == [
        "rollout.execution.capacity_chunks", "rollout.execution.compaction", "rollout.execution.early_exit",
        "rollout.execution.remat_decisions"]


def test_what_the_rollout_computes_is_neither_resumable_nor_left_out():
    for field in dataclasses.fields(RolloutConfig):
        if field.name == "execution":
            continue
        path = f"rollout.{field.name}"
        assert not config_lib.covers(train.RESUMABLE_CHANGES, path), path
        assert not config_lib.covers(records.FINGERPRINT_SKIP, path), path
    cfg = presets.get("synth")
    assert records.fingerprint(dataclasses.replace(cfg, rollout=dataclasses.replace(cfg.rollout, top_k=3))) \
        != records.fingerprint(cfg)


def test_a_config_file_from_before_the_move_loads_with_its_execution_settings():
    old = json.loads((REPO / "tests" / "fixtures" / "run_a93d58b" / "config.json").read_text())
    assert "early_exit" in old["rollout"] and "execution" not in old["rollout"]
    old["rollout"]["capacity_chunks"] = 3
    old["rollout"]["early_exit"] = False
    cfg = config_lib.from_dict(old)
    assert cfg.rollout.execution == ExecutionConfig(early_exit=False, capacity_chunks=3)
    assert "capacity_chunks" in old["rollout"]  # the caller's dict is left as it was
    assert config_lib.from_json(config_lib.to_json(cfg)) == cfg


def test_set_takes_an_execution_setting_by_its_old_name_too():
    cfg = presets.get("r2r_cpu")
    new = config_lib.override(cfg, ["rollout.capacity_chunks=2", "rollout.execution.early_exit=false"])
    assert new.rollout.execution == ExecutionConfig(early_exit=False, capacity_chunks=2)
    with pytest.raises(ConfigError, match=r"rollout\.execution\.capacity_chunks must be >= 1"):
        config_lib.override(cfg, ["rollout.capacity_chunks=0"])
