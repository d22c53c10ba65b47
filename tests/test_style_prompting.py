"""Prompt templates (sandboxed, rendered from the weights contract) and scene facts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from services.common import weights
from services.common.contract.scene import AgentState, EgoState, LaneGeometry, SceneState
from services.style.answer import Decision, parse_answer, schema_form
from services.style.facts import SceneFacts, facts_from_scene, scenario_kind
from services.style.fewshot import Example
from services.style.prompting import (
    DEFAULT_TEMPLATE_DIR,
    PromptBuilder,
    PromptTemplateError,
    build_prompt,
)
from tests.conftest import agent, make_scene, straight_lanes

FACTS = SceneFacts(
    kind="highway", speed_mps=24.5, lane_index=1, lane_count=4, n_vehicles_50m=3,
    nearest_ahead_gap_m=18.25, nearest_ahead_rel_speed_mps=-2.5, nearest_behind_gap_m=None,
    left_lane_free=True, right_lane_free=False, speed_min_mps=20.0, speed_max_mps=30.0,
)
ANSWER = {"style": "conservative", "rationale": "close leader",
          "adjustments": [{"weight": "w_coll", "level": "I", "factor": 2.0}]}


def _example(id_: str, **changes: object) -> Example:
    facts = SceneFacts(**{**FACTS.to_dict(), **changes})
    return Example(id=id_, kind=facts.kind, facts=facts, answer=ANSWER)


# ----------------------------------------------------------------------------- rendering
def test_default_templates_build_messages() -> None:
    examples = [_example("ex-1", n_vehicles_50m=7), _example("ex-2", nearest_ahead_gap_m=None)]
    prompt = PromptBuilder().build(FACTS, examples)
    roles = [m["role"] for m in prompt.messages]
    assert roles == ["system", "user", "assistant", "user", "assistant", "user"]
    assert all(set(m) == {"role", "content"} and isinstance(m["content"], str)
               for m in prompt.messages)
    assert isinstance(parse_answer(prompt.messages[2]["content"]), Decision)
    assert json.loads(prompt.messages[2]["content"]) == schema_form(ANSWER)  # as a constrained decoder writes it
    current = prompt.messages[-1]["content"]
    assert "attached image" in current and "attached image" not in prompt.messages[1]["content"]
    assert "24.5 m/s" in current and "18.2 m" in current and "-2.5 m/s" in current
    assert "lane: 2 of 4" in current and "vehicles within 50 m: 3" in current
    assert "vehicles within 50 m: 7" in prompt.messages[1]["content"]
    assert "none within 100 m" in prompt.messages[3]["content"]
    assert prompt.example_ids == ("ex-1", "ex-2")
    assert len(prompt.prompt_hash) == 64 and len(prompt.system_hash) == 64


def test_system_prompt_states_the_contract() -> None:
    system = PromptBuilder().render_system()
    for name, base in weights.BASE_WEIGHTS.items():
        assert f"| {name} | {base:g} |" in system
    for level, (low, high) in weights.LEVEL_RANGES.items():
        assert f"level {level}: factor {low:g} to {high:g}" in system
    assert "Never lower w_coll" in system
    schema_text = system.split("```json")[1].split("```")[0]
    assert json.loads(schema_text)["required"] == ["style", "adjustments", "rationale"]


def test_weights_are_rendered_from_code(monkeypatch: pytest.MonkeyPatch) -> None:
    builder = PromptBuilder()
    before = builder.build(FACTS)
    monkeypatch.setitem(weights.BASE_WEIGHTS, "w_dev", 7.25)
    monkeypatch.setitem(weights.LEVEL_RANGES, "II", (1.05, 1.35))
    after = builder.build(FACTS)
    assert "| w_dev | 7.25 |" in after.messages[0]["content"]
    assert "level II: factor 1.05 to 1.35" in after.messages[0]["content"]
    assert "| w_dev | 3.5 |" in before.messages[0]["content"]
    assert after.system_hash != before.system_hash and after.prompt_hash != before.prompt_hash


def test_templates_do_not_retype_the_contract() -> None:
    for path in DEFAULT_TEMPLATE_DIR.glob("*.j2"):
        text = path.read_text()
        for name in weights.BASE_WEIGHTS:
            assert name not in text, f"{path.name} types {name}"
        for low, high in weights.LEVEL_RANGES.values():
            assert f"{low:g} to {high:g}" not in text


def test_hash_is_deterministic_and_tracks_facts() -> None:
    a = build_prompt(FACTS)
    b = build_prompt(FACTS)
    c = build_prompt(SceneFacts(**{**FACTS.to_dict(), "speed_mps": 26.0}))
    assert a.prompt_hash == b.prompt_hash and a.messages == b.messages
    assert c.prompt_hash != a.prompt_hash and c.system_hash == a.system_hash


# ----------------------------------------------------------------------------- broken templates
def _template_dir(tmp_path: Path, system: str, question: str = "{{ facts.kind }}\n") -> Path:
    (tmp_path / "system.md.j2").write_text(system)
    (tmp_path / "question.md.j2").write_text(question)
    return tmp_path


def test_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    directory = _template_dir(tmp_path, "line one\nline two\n{% for w in weights %}\nno end\n")
    with pytest.raises(PromptTemplateError) as info:
        PromptBuilder(directory)
    err = info.value
    assert err.file.endswith("system.md.j2") and err.line is not None and err.line >= 3
    assert str(err).startswith(f"{err.file}:{err.line}: syntax error")


def test_undefined_variable_names_file_and_line(tmp_path: Path) -> None:
    directory = _template_dir(tmp_path, "ok\n", question="a\nb\n{{ facts.kind }} {{ facts.colour }}\n")
    builder = PromptBuilder(directory)  # compiles fine
    with pytest.raises(PromptTemplateError) as info:
        builder.build(FACTS)
    err = info.value
    assert err.file.endswith("question.md.j2") and err.line == 3
    assert "undefined" in err.reason and "colour" in err.reason
    assert "\n" not in str(err)


def test_sandbox_escape_is_rejected(tmp_path: Path) -> None:
    directory = _template_dir(tmp_path, "fine\n{{ ''.__class__.__mro__ }}\n")
    with pytest.raises(PromptTemplateError) as info:
        PromptBuilder(directory).build(FACTS)
    assert info.value.line == 2 and "sandbox violation" in info.value.reason
    directory = _template_dir(tmp_path, "{{ weights.__class__.__subclasses__() }}\n")
    with pytest.raises(PromptTemplateError, match="sandbox violation"):
        PromptBuilder(directory).build(FACTS)


def test_missing_template(tmp_path: Path) -> None:
    (tmp_path / "system.md.j2").write_text("x")
    with pytest.raises(PromptTemplateError, match="question.md.j2: template not found"):
        PromptBuilder(tmp_path)
    with pytest.raises(PromptTemplateError, match="directory not found"):
        PromptBuilder(tmp_path / "nope")


# ----------------------------------------------------------------------------- scene facts
def _scene(agents: list[AgentState], lane_index: int = 1, scenario: str = "highway-v0") -> SceneState:
    """Three straight lanes, the ego at x = 100 m, 25 m/s on lane ``lane_index``."""
    return make_scene(EgoState(x_m=100.0, y_m=lane_index * 4.0, heading_rad=0.0, speed_mps=25.0), agents,
                 straight_lanes(3), scenario=scenario, seed=0, ego_lane=lane_index, target_x_m=400.0,
                 lane_index=lane_index, lane_count=3)


def test_facts_from_scene() -> None:
    agents = [
        agent(1, 130.0, 4.0, 22.0),   # ahead, same lane: gap 30 - 5 = 25 m, closing 3 m/s
        agent(2, 160.0, 4.3, 30.0),   # farther ahead, same lane
        agent(3, 88.0, 4.0, 25.0),    # behind, same lane: gap 12 - 5 = 7 m
        agent(4, 105.0, 0.2, 25.0),   # beside, left lane (lower index): left not free
        agent(5, 140.0, 8.0, 25.0),   # right lane, 35 m ahead: right lane still free
        agent(6, 300.0, 0.0, 25.0),   # far away
    ]
    f = facts_from_scene(_scene(agents))
    assert f.kind == "highway" and f.lane_index == 1 and f.lane_count == 3
    assert f.n_vehicles_50m == 4  # agents 1, 3, 4, 5 (agent 2 is 60 m away)
    assert f.nearest_ahead_gap_m == pytest.approx(25.0)
    assert f.nearest_ahead_rel_speed_mps == pytest.approx(-3.0)
    assert f.nearest_behind_gap_m == pytest.approx(7.0)
    assert f.left_lane_free is False and f.right_lane_free is True
    assert (f.speed_mps, f.speed_min_mps, f.speed_max_mps) == (25.0, 20.0, 30.0)


def test_facts_empty_road_and_edge_lanes() -> None:
    f = facts_from_scene(_scene([], lane_index=0, scenario="merge-v0"))
    assert f.kind == "merge" and f.n_vehicles_50m == 0
    assert f.nearest_ahead_gap_m is None and f.nearest_ahead_rel_speed_mps is None
    assert f.nearest_behind_gap_m is None
    assert f.left_lane_free is False  # there is no lane left of lane 0
    assert f.right_lane_free is True
    right_edge = facts_from_scene(_scene([agent(1, 100.0, 4.0, 25.0)], lane_index=2))
    assert right_edge.right_lane_free is False and right_edge.left_lane_free is False


def test_facts_on_a_rotated_road() -> None:
    """Same scene turned by 90°: the facts do not depend on the world orientation."""
    heading = math.pi / 2
    lanes = [LaneGeometry.from_points(id=f"a>b#{i}", points=[(-4.0 * i, 0.0), (-4.0 * i, 500.0)],
                          width_m=4.0, speed_limit_mps=30.0) for i in range(2)]
    scene = SceneState(
        scenario="roundabout-v0", seed=0, episode_id="test", step=0, sim_time_s=0.0, dt_s=0.1,
        ego=EgoState(x_m=0.0, y_m=100.0, heading_rad=heading, speed_mps=10.0),
        agents=[AgentState(id=1, x_m=0.0, y_m=120.0, heading_rad=heading, speed_mps=12.0,
                           vx_mps=0.0, vy_mps=12.0)],
        lanes=lanes, ego_lane=0, target_x_m=0.0, target_y_m=400.0,
        speed_min_mps=5.0, speed_max_mps=15.0, lane_index=0, lane_count=2,
    )
    f = facts_from_scene(scene)
    assert f.kind == "roundabout"
    assert f.nearest_ahead_gap_m == pytest.approx(15.0)
    assert f.nearest_ahead_rel_speed_mps == pytest.approx(2.0)


def test_unknown_scenario_kind() -> None:
    assert scenario_kind("highway-fast-v0") == "highway"
    with pytest.raises(ValueError, match="'parking-v0'"):
        scenario_kind("parking-v0")
