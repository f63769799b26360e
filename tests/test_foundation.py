"""Configs, stage markers, atomic writes and the error family."""
from dataclasses import dataclass

import pytest

from mvsrecon.config import changed_keys, config_hash, to_dict
from mvsrecon.errors import MvsreconError, StageConfigError
from mvsrecon.io.atomic import atomic_path, write_json_atomic
from mvsrecon.stage import check_stage, read_marker, write_marker


@dataclass
class Conf:
    a: int = 1
    b: str = "x"


def test_config_hash_is_stable_and_sensitive():
    assert config_hash(Conf()) == config_hash(Conf())
    assert config_hash(Conf()) != config_hash(Conf(a=2))
    assert to_dict(Conf(b="y")) == {"a": 1, "b": "y"}


def test_changed_keys_nested():
    assert changed_keys({"a": 1, "n": {"x": 1, "y": 2}}, {"a": 1, "n": {"x": 1, "y": 3}, "z": 0}) == ["n.y", "z"]


def test_stage_marker_skip_resume_and_config_change(tmp_path):
    assert not check_stage(tmp_path, "s", Conf()).done
    write_marker(tmp_path, "s", Conf(), complete=False)
    assert not check_stage(tmp_path, "s", Conf()).done  # same config, unfinished: resume
    write_marker(tmp_path, "s", Conf())
    assert check_stage(tmp_path, "s", Conf()).done
    with pytest.raises(StageConfigError, match=r"changed: --a") as e:
        check_stage(tmp_path, "s", Conf(a=5))
    assert "--overwrite" in str(e.value)
    with pytest.raises(StageConfigError, match="holds the 's' stage"):
        check_stage(tmp_path, "other", Conf())
    assert not check_stage(tmp_path, "s", Conf(a=5), overwrite=True).done
    assert read_marker(tmp_path) is None  # overwrite drops the stale marker first


def test_a_stage_that_never_finished_restarts_with_a_new_config(tmp_path):
    write_marker(tmp_path, "s", Conf(), complete=False)  # e.g. SfM that failed on one photo
    state = check_stage(tmp_path, "s", Conf(a=5))  # the user fixed the input: no --overwrite needed
    assert not state.done and state.restarted and read_marker(tmp_path) is None
    write_marker(tmp_path, "s", Conf(), complete=False)
    with pytest.raises(StageConfigError, match=r"changed: --a"):  # a resumable run that refuses it
        check_stage(tmp_path, "s", Conf(a=5), restart=False)


def test_atomic_write_leaves_no_partial_file(tmp_path):
    target = tmp_path / "sub" / "f.json"
    write_json_atomic(target, {"k": 1})
    assert target.read_text().strip().startswith("{")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert '"k": 1' in target.read_text()  # the old file survives
    assert sorted(p.name for p in target.parent.iterdir()) == ["f.json"]  # no temp left


def test_error_message_has_path_and_fix(tmp_path):
    e = MvsreconError("bad thing", tmp_path, "do this")
    assert str(tmp_path) in str(e) and "do this" in str(e)


def test_steps_mark_an_interrupted_step_apart_from_a_failed_one():
    from mvsrecon.stage import Steps

    events = []
    for exc, status in ((KeyboardInterrupt, "interrupted"), (ValueError, "failed")):
        events.clear()
        with pytest.raises(exc):
            with Steps(events.append, "s") as steps:
                steps.begin("work")
                raise exc
        assert [(e.name, e.status) for e in events] == [("work", "begin"), ("work", status)]
