"""The config groups' schemas (nbv/schema.py): every group's YAML extends its schema, the schema
adds no key and changes no value or type of the composed config, and Hydra refuses a value of the
wrong type when it composes (the workflow and the `nbv` command name the reason on one line)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf, ValidationError

from nbv import schema
from nbv.io import NBVError

from .conftest import make_cfg

REPO = Path(__file__).resolve().parent.parent
GROUP_OF = {"sensor": "sensor", "viewsphere": "viewsphere", "grid": "grid", "oracle": "oracle",
            "train": "train", "eval": "eval", "objects": "objects", "objects_dir": "objects",
            "objects_mixed": "objects"}


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (REPO / "conf" / group).glob("*.yaml"))


@pytest.mark.parametrize("group", ["sensor", "viewsphere", "grid", "oracle", "train", "eval",
                                   "objects"])
def test_every_option_of_a_group_is_typed_by_its_schema(group):
    """Each conf/<group>/*.yaml composes onto its dataclass, with the dataclass's fields in its
    order and no value left ??? (the YAML holds every value; the schema only the types)."""
    for option in _options(group):
        extra = ["objects.dir=/m"] if option == "dir" else []
        cfg = make_cfg(f"{group}={option}", *extra)
        cls = {"dir": schema.DirObjectsSchema, "ycb_pybullet": schema.MixedObjectsSchema,
               "ycb_large_pybullet": schema.MixedObjectsSchema,
               "ycb_pybullet_shapes": schema.MixedObjectsSchema}.get(option, schema.SCHEMAS[group])
        assert OmegaConf.get_type(cfg, group) is cls, (group, option)
        assert list(cfg[group].keys()) == [f.name for f in dataclasses.fields(cls)], option
        assert not OmegaConf.missing_keys(cfg[group]), (group, option)


def test_no_schema_is_an_option_of_its_group():
    """The schemas live in a group of their own (schema/<name>): grid=schema selects nothing."""
    with pytest.raises(ConfigCompositionException, match="Available options in 'grid'"):
        make_cfg("grid=schema")
    assert set(schema.SCHEMAS) == set(GROUP_OF)
    schema.register()                                    # once per process; again is a no-op
    from hydra.core.config_store import ConfigStore

    stored = ConfigStore.instance().repo["schema"]
    assert {n.removesuffix(".yaml") for n in stored} == set(schema.SCHEMAS)


@pytest.mark.parametrize("override,value", [
    ("train.val_fraction=0", 0),            # an integer stays an integer (Number: int or float)
    ("train.lr=1", 1),
    ("train.lr=3e-3", 0.003),
    ("grid.margin=0.1", 0.1),
    ("train.ema=0.99", 0.99),
    ("train.ema=null", None),
    ("train.dagger_at=4", 4),               # Any: one epoch or a list
    ("train.dagger_at=[4,7]", [4, 7]),
    ("objects.scale=auto", "auto"),
    ("objects.scale=0.001", 0.001),
    ("sensor.cx=160", 160),
    ("train.dag_seeds=[0,1]", [0, 1]),
    ("++eval.models.nbvnet=[a.pt,b.pt]", ["a.pt", "b.pt"]),
    ("+eval.models.mynet=x.pt", "x.pt"),
])
def test_values_keep_the_type_they_are_given(override, value):
    key = override.lstrip("+").split("=", 1)[0]
    got = OmegaConf.to_container(make_cfg(override), resolve=True)
    for k in key.split("."):
        got = got[k]
    assert got == value and type(got) is type(value), (override, got)


def test_the_training_settings_serialise_as_before():
    """No enum anywhere: the checkpoint fingerprint's json.dumps of train.* reads the YAML."""
    for preset in ("paper", "quick"):
        t = OmegaConf.to_container(make_cfg(f"experiment={preset}").train, resolve=True)
        text = json.dumps(t, sort_keys=True)
        assert json.loads(text) == t
        assert all(isinstance(v, (str, int, float, bool, list, type(None))) for v in t.values())
    assert t["lr"] == 1.0e-3 and t["epochs"] == 12 and t["ema"] == 0.99 and t["dag_seeds"] is None


@pytest.mark.parametrize("override,reason", [
    ("grid.resolution=abc", "could not be converted to Integer"),
    ("train.epochs=2.5", "could not be converted to Integer"),
    ("train.batch_size=true", "could not be converted to Integer"),
    ("train.ema=true", "incompatible with type hint"),
    ("sensor.cx=abc", "incompatible with type hint"),
    ("train.lr=null", "is not Optional"),
    ("eval.protocols=paper", "is not a ListConfig"),
    ("oracle.iss.min_neighbors=x", "could not be converted to Integer"),
])
def test_a_value_of_the_wrong_type_is_refused_when_composed(override, reason):
    with pytest.raises(ConfigCompositionException) as e:
        make_cfg(override)
    assert isinstance(e.value.__cause__, ValidationError) and reason in str(e.value.__cause__)
    from nbv.workflow import _compose

    with pytest.raises(NBVError, match=f"^hydra: Error merging override {override}: .*{reason}"):
        _compose([override])


def test_the_nbv_command_names_the_reason_on_one_line():
    from nbv.cli import compose_cfg

    with pytest.raises(NBVError) as e:
        compose_cfg("quick", ["grid.resolution=abc"])
    msg = str(e.value)
    assert msg.startswith("--set grid.resolution=abc: ") and "\n" not in msg
    assert "could not be converted to Integer" in msg


def test_an_app_refuses_a_wrong_type_with_hydras_message(tmp_path):
    p = subprocess.run([sys.executable, "-m", "nbv.stages.views", "grid.resolution=abc",
                        f"io.out={tmp_path / 'v.json'}"], cwd=REPO, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 1
    assert "Error merging override grid.resolution=abc" in p.stderr
    assert "could not be converted to Integer" in p.stderr
    assert "full_key: grid.resolution" in p.stderr
    assert not (tmp_path / "v.json").exists()


def test_ranges_and_choices_stay_with_the_checks():
    """A type is right but the value is not: nbv.checks refuses it by name, as before."""
    from nbv.checks import check_config

    for override, message in (("train.lr=0", "train.lr=0: expected a learning rate > 0"),
                              ("grid.margin=50", "grid.margin=50: expected a fraction in [0, 1.5]"),
                              ("sensor.noise.base=-1", "sensor.noise.base=-1: expected a number"),
                              ("train.epochs=0", "train.epochs=0: expected an integer >= 1"),
                              ("train.precision=fp16", "train.precision='fp16': expected fp32"),
                              ("oracle.reference=all", "oracle.reference='all': expected"),
                              ("train.lr=nan", "train.lr=nan: expected a non-negative number"),
                              ("objects.scale=big", "objects.scale='big': expected null")):
        with pytest.raises(NBVError) as e:
            check_config(make_cfg(override))
        assert message in str(e.value), (override, str(e.value))
