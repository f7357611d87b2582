"""The example configurations in docs/ are what the loaders accept (the docs cannot drift)."""

import tomllib
from pathlib import Path

import pytest

from colloc.base.errors import ConfigError
from colloc.fusion.engine import DEFAULTS, FusionEngine
from colloc.hub import swarm
from colloc.unit import config as unit_config

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_unit_example_loads():
    cfg = unit_config.load(DOCS / "unit.example.toml")
    assert cfg.unit_id == 1 and cfg.pair == ("green", "red")
    assert sorted(cfg.peers) == [2, 3]


def test_swarm_example_loads_and_builds_an_engine():
    cfg = swarm.load(DOCS / "swarm.example.toml")
    assert [u.unit_id for u in cfg.units] == [3]
    assert sorted(cfg.anchors) == [1, 2]
    FusionEngine(cfg.unit_ids, cfg.anchors, **cfg.fusion)


def test_swarm_example_names_only_real_fusion_options():
    text = (DOCS / "swarm.example.toml").read_text()
    fusion = text.split("[fusion]", 1)[1].split("[[unit]]", 1)[0]
    commented = [line.strip().removeprefix("# ") for line in fusion.splitlines()
                 if line.strip().startswith("# ")]
    pairs = [line.split("#")[0].split("=", 1) for line in commented if "=" in line]
    shown = {k.strip(): tomllib.loads(f"v = {v.strip()}")["v"] for k, v in pairs}
    assert shown and set(shown) <= set(DEFAULTS), shown
    effective = {**DEFAULTS, **swarm.HUB_FUSION_DEFAULTS}
    wrong = {k: (v, effective[k]) for k, v in shown.items() if v != effective[k]}
    assert not wrong, f"docs/swarm.example.toml shows stale defaults: {wrong}"


def test_a_typo_in_the_swarm_config_names_the_file(tmp_path):
    bad = tmp_path / "swarm.toml"
    bad.write_text("[[anchor]]\nid = 1\nx_m = 'east'\n")
    with pytest.raises(ConfigError, match="swarm.toml"):
        swarm.load(bad)


@pytest.mark.parametrize("text, match", [
    ("[[anchors]]\nid = 1\n", "unknown key 'anchors'"),
    ("[swarm]\ntypo_key = 1\n", r"\[swarm\]: unknown key 'typo_key'"),
    ("[[unit]]\nid = 3\nbogus = 1\n", r"unit\[0\]: unknown key 'bogus'"),
    ('[[unit]]\nid = 3\nsign_autopilot = "false"\n', "true or false"),
    ("[fusion]\nq_acc_typo = 1.0\n", r"\[fusion\] unknown key 'q_acc_typo'"),
])
def test_swarm_config_typos_are_errors(tmp_path, text, match):
    bad = tmp_path / "swarm.toml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=match):
        swarm.load(bad)
