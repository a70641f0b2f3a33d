"""Plant versions: every built-in plant sets one, each run records it, and replay refuses a
record made with another version of the model."""

from __future__ import annotations

import re

import pytest
from cbf_tune.plants.quadratic import QuadraticPlant

import cbf_tune
from cbf_tune import RunConfig, load_record, register_plant, replay, run
from cbf_tune.errors import RecordError
from cbf_tune.plant_api import get_plant_class

BUILTIN = ["quadratic", "nonconvex", "two_constraints", "steering", "prad", "lebt"]


@pytest.fixture
def scratch_registry(monkeypatch):
    """Registrations made by a test vanish after it."""
    reg = cbf_tune.plant_api.registry._DEFAULT
    monkeypatch.setattr(reg, "_factories", dict(reg._factories))


class Variant(QuadraticPlant):
    """A plant whose model "changes" in the test (its version is patched)."""

    name = "quadratic_variant"
    version = "1"


@pytest.mark.parametrize("name", BUILTIN)
def test_every_builtin_plant_sets_its_own_version(name):
    cls = get_plant_class(name)
    assert "version" in vars(cls), f"{cls.__name__} inherits its version instead of setting it"
    assert isinstance(cls.version, str) and cls.version


def test_run_records_the_plant_version_and_it_survives_saving(tmp_path):
    res = run(RunConfig(plant="quadratic", steps=20), progress=False)
    assert res.meta["plant_version"] == QuadraticPlant.version == "1"
    back = load_record(res.save(tmp_path / "q.nc"))
    assert back.meta["plant_version"] == "1"
    _, diff = replay(back)  # same version: replays exactly
    assert diff == 0.0


def test_replay_refuses_a_record_of_another_version(scratch_registry, monkeypatch, tmp_path):
    register_plant(Variant.name, Variant)
    path = run(RunConfig(plant=Variant.name, steps=20), progress=False).save(tmp_path / "v.nc")
    monkeypatch.setattr(Variant, "version", "2")  # the model changed after the record
    want = (
        "this record of plant 'quadratic_variant' has plant version '1', the installed plant "
        "is version '2': the model differs, so a replay would not reproduce it. Run the "
        "config again with cbf_tune.run(RunConfig.from_mapping(record.config))"
    )
    with pytest.raises(RecordError, match=re.escape(want)):
        replay(path)


def test_replay_refuses_a_record_without_a_plant_version():
    res = run(RunConfig(plant="quadratic", steps=20), progress=False)
    del res.meta["plant_version"]  # as in a record written before plant versions existed
    with pytest.raises(RecordError, match=r"plant version no version \(older than plant"):
        replay(res)


def test_replay_checks_a_plant_built_by_a_factory_function(scratch_registry, monkeypatch):
    register_plant("variant_factory", lambda **kw: Variant(**kw))
    res = run(RunConfig(plant="variant_factory", steps=20), progress=False)
    assert res.meta["plant_version"] == "1"
    monkeypatch.setattr(Variant, "version", "2")
    with pytest.raises(RecordError, match="has plant version '1', the installed plant is "):
        replay(res)
