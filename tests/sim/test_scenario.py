"""Scenario files: the built-ins load; mistakes name the key and the file."""

import pytest

from colloc.base.errors import ConfigError
from colloc.sim.scenario import DEFAULT_SURVEY_MARKS_M, EvaluationSpec, available, load

GOOD = """
name = "mine"
[area]
x_m = [0.0, 5.0]
y_m = [0.0, 5.0]
[[unit]]
id = 1
top = "green"
bottom = "red"
trajectory = { kind = "static", pose = [1.0, 1.0, 0.0] }
[[unit]]
id = 2
top = "blue"
bottom = "yellow"
trajectory = { kind = "waypoints", speed_mps = 0.2 }
"""


def test_builtin_scenarios_load():
    names = available()
    assert {"paper-stationary", "paper-zigzag", "intercal", "swarm"} <= set(names)
    for name in names:
        sc = load(name)
        assert sc.units and sc.evaluation.kind
    swarm = load("swarm")
    assert sum(not u.anchor for u in swarm.units) >= 8 and sum(u.anchor for u in swarm.units) >= 2
    st = load("paper-stationary")
    assert len(st.unit(3).trajectory["positions"]) == 90
    assert st.landmark.radius_m == 0.053 and st.landmark.height_m == 0.2


def test_a_file_by_path(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text(GOOD)
    sc = load(p)
    assert sc.name == "mine" and [u.id for u in sc.units] == [1, 2]


@pytest.mark.parametrize("edit, key", [
    (lambda t: t.replace('x_m = [0.0, 5.0]', 'x_m = [5.0, 0.0]'), "area.x_m"),
    (lambda t: t.replace('top = "green"', 'top = 3'), "unit[0].top"),
    (lambda t: t.replace('pose = [1.0, 1.0, 0.0]', 'pose = [1.0, 1.0]'), "unit[0].trajectory.pose"),
    (lambda t: t.replace('kind = "waypoints"', 'kind = "teleport"'), "unit[1].trajectory.kind"),
    (lambda t: t.replace('speed_mps = 0.2', 'speed_mps = -0.2'),
     "unit[1].trajectory.speed_mps"),
    (lambda t: t.replace('id = 2', 'id = 1'), "unit"),
    (lambda t: t + '\n[camera]\nwidht_px = 320\n', "camera.widht_px"),
    (lambda t: t + '\n[lidar]\ndivergence_rad = 0\n', "lidar.divergence_rad"),
    (lambda t: t + '\n[[fault]]\nkind = "lidar_bus_error"\nunit = 9\nrate = 0.1\n',
     "fault[0].unit"),
    (lambda t: t.replace('bottom = "red"', 'bottom = "green"'), "unit[0].bottom"),
    (lambda t: t.replace('[area]', '[areaa]'), "areaa"),
])
def test_errors_name_the_key_and_the_file(tmp_path, edit, key):
    p = tmp_path / "bad.toml"
    p.write_text(edit(GOOD))
    with pytest.raises(ConfigError) as err:
        load(p)
    assert str(p) in str(err.value) and f"'{key}'" in str(err.value)


def test_missing_key_and_bad_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(GOOD.replace('bottom = "red"\n', ""))
    with pytest.raises(ConfigError, match=r"unit\[0\]\.bottom': missing"):
        load(p)
    p.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(p)


def test_unknown_name_lists_the_builtins():
    with pytest.raises(ConfigError, match="paper-stationary"):
        load("no-such-scenario")


def _load_text(folder, text: str, name: str = "eval.toml"):
    p = folder / name
    p.write_text(text)
    return load(p)


def test_evaluation_is_read_typed(tmp_path):
    text = GOOD + ('\n[evaluation]\nkind = "stationary"\ntarget = 2\ntrials = 4\nreliable_m = 5\n'
                   'survey_marks_m = [[1, 0], [2, 1.5], [3, -1]]\n')
    ev = _load_text(tmp_path, text).evaluation
    assert ev == EvaluationSpec(kind="stationary", target=2, trials=4, reliable_m=5.0,
                                survey_marks_m=((1.0, 0.0), (2.0, 1.5), (3.0, -1.0)))
    assert isinstance(ev.reliable_m, float)
    # no [evaluation]: a swarm, every setting its default
    assert _load_text(tmp_path, GOOD).evaluation == EvaluationSpec()
    ev = _load_text(tmp_path, GOOD + '\n[evaluation]\nkind = "track"\ntarget = 2\n').evaluation
    assert ev.survey_marks_m == DEFAULT_SURVEY_MARKS_M and ev.trials == EvaluationSpec.trials


@pytest.mark.parametrize("evaluation, key, message", [
    ('kind = "swarm"\ntarget = 2\n', "target", "unknown key"),  # a swarm reads no target
    ('kind = "track"\ntarget = 2\ntrials = 4\n', "trials", "unknown key"),
    ('kind = "intercal"\ntarget = 2\nreliable_m = 8.0\n', "reliable_m", "unknown key"),
    ('kind = "stationary"\ntarget = 2\ntrails = 4\n', "trails", "unknown key"),
    ('kind = "teleport"\n', "kind", "must be one of"),
    ('kind = "stationary"\ntarget = 9\n', "target", "must be a [[unit]] id (one of [1, 2])"),
    ('kind = "stationary"\ntarget = "2"\n', "target", "must be an integer"),
    ('kind = "stationary"\ntarget = true\n', "target", "must be an integer"),
    ('kind = "stationary"\ntarget = 2\ntrials = 0\n', "trials", "must be > 0"),
    ('kind = "intercal"\ntarget = 2\ntrials = 2.5\n', "trials", "must be an integer"),
    ('kind = "stationary"\ntarget = 2\nreliable_m = -1.0\n', "reliable_m", "must be > 0"),
    ('kind = "stationary"\ntarget = 2\nreliable_m = nan\n', "reliable_m", "must be finite"),
    ('kind = "track"\ntarget = 2\nsurvey_marks_m = [[1.0, 2.0]]\n', "survey_marks_m",
     "must be >= 3 [x_m, y_m] pairs"),
    ('kind = "track"\ntarget = 2\nsurvey_marks_m = [[1, 2], [3, 4], [5]]\n', "survey_marks_m",
     "must be >= 3 [x_m, y_m] pairs"),
    ('kind = "track"\ntarget = 2\nsurvey_marks_m = [[1, 2], [3, 4], [5, inf]]\n',
     "survey_marks_m", "must be >= 3 [x_m, y_m] pairs"),
    ('kind = "track"\ntarget = 2\nsurvey_marks_m = "marks"\n', "survey_marks_m",
     "must be an array"),
])
def test_evaluation_refuses_with_file_line_and_key(tmp_path, evaluation, key, message):
    text = GOOD + "\n[evaluation]\n" + evaluation
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        load(p)
    lines = text.splitlines()
    line = next(i for i, t in enumerate(lines, start=1)
                if i > lines.index("[evaluation]") and t.startswith(f"{key} ="))
    assert str(err.value).startswith(f"{p}:{line}: key 'evaluation.{key}': {message}")


def test_evaluation_target_defaults_to_unit_0_and_must_exist(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(GOOD + '\n[evaluation]\nkind = "track"\n')
    with pytest.raises(ConfigError, match=r"key 'evaluation.target': must be a \[\[unit\]\] id "
                                          r"\(one of \[1, 2\]\), got 0"):
        load(p)
    p.write_text(GOOD.replace("id = 1", "id = 0") + '\n[evaluation]\nkind = "track"\n')
    assert load(p).evaluation.target == 0
