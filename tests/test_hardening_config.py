"""Hardening, configuration: a bad zenoh config, stack file or scenario override gets ONE clear
line (no traceback), from the command and from each service.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from services.common import bus as busmod
from services.common.bus import BusConfig, BusConfigError, BusError, open_session
from services.launch import stack as stackmod
from services.launch.stack import StackError
from services.sim.scenarios import SCENARIOS, ScenarioError, get_scenario
from tests.hardening import one_line, service_args


# ------------------------------------------------------------------------ zenoh config
ZENOH_FILES = {
    "mode_type": ("{\n  mode: 42,\n}\n", ["line 2, column", "invalid type: integer `42`",
                                          "'router', 'peer' or 'client'"]),
    "mode_value": ("{\n  mode: 'banana',\n}\n", ["line 2", "unknown variant `banana`"]),
    "bool_type": ("{\n  mode: 'peer',\n  scouting: { multicast: { enabled: 'yes' } },\n}\n",
                  ["line 3", 'invalid type: string "yes", expected a boolean']),
    "endpoints_type": ("{ listen: { endpoints: 'tcp/127.0.0.1:0' } }",
                       ["expected list of endpoints"]),
    "unknown_top": ("{\n  mode: 'peer',\n  bogus: 1,\n}\n", ["line 3", "unknown field `bogus`",
                                                             "expected one of `id`"]),
    "unknown_nested": ("{ transport: { link: { tls: { root_ca: 'x' } } } }",
                       ["unknown field `root_ca`", "`root_ca_certificate`"]),
    "acl_type": ("{ access_control: { enabled: true, default_permission: 'maybe' } }",
                 ["unknown variant `maybe`"]),
    "syntax": ("{ mode: 'peer', ", []),
    "empty": ("", ["Empty config file"]),
}


@pytest.mark.parametrize("case", list(ZENOH_FILES))
def test_bad_zenoh_config_file_is_one_line(case: str, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    text, expected = ZENOH_FILES[case]
    path = tmp_path / f"{case}.json5"
    path.write_text(text)
    for attempt in (lambda: BusConfig.resolve(str(path)).to_zenoh(),
                    lambda: open_session(str(path))):
        with pytest.raises(BusConfigError) as err:
            attempt()
        message = one_line(str(err.value))
        assert message.startswith(f"zenoh config file {str(path)!r} is invalid: "), message
        for part in expected:
            assert part in message, (part, message)
    monkeypatch.setenv(busmod.ENV_CONFIG, str(path))  # the same through $ZENOH_CONFIG
    with pytest.raises(BusConfigError, match=case):
        open_session()


def test_missing_zenoh_config_and_bad_endpoints_are_one_line(tmp_path: Path) -> None:
    missing = tmp_path / "nope.json5"
    with pytest.raises(BusConfigError) as err:
        open_session(str(missing))
    assert one_line(str(err.value)) == f"zenoh config file {str(missing)!r} not found"
    with pytest.raises(BusConfigError) as err:
        open_session(listen="bogus", connect=[])
    message = one_line(str(err.value))
    assert "bad zenoh listen endpoints ['bogus']" in message and "<protocol>/<address>" in message
    with pytest.raises(BusError) as err:
        open_session(listen="tcp/127.0.0.1:notaport", connect=[])
    assert "invalid port" in one_line(str(err.value))


def test_services_exit_with_one_line_on_a_bad_zenoh_config(tmp_path: Path) -> None:
    """`comdrive planner|style --zenoh-config BAD`: SystemExit with one line, no traceback."""
    from services.planner import service as planner_service
    from services.style import service as style_service

    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 42 }")
    for name, module, extra in (("planner", planner_service, ["--planner", "fts"]),
                                ("style", style_service, ["--backend", "mock://", "--shots", "0"])):
        for path in (bad, tmp_path / "missing.json5"):
            args = service_args(module, [*extra, "--zenoh-config", str(path)])
            with pytest.raises(SystemExit) as exc:
                module.run(args)
            message = one_line(str(exc.value.code))
            assert message.startswith(f"comdrive {name}: zenoh config file {str(path)!r}"), message


# -------------------------------------------------------------------------- stack file
STACKS = {
    "listen_type": ("[launcher]\nlisten = 7447\n[[service]]\nname = 'sim'\n",
                    "[launcher] listen must be an endpoint"),
    "timeout_type": ("[launcher]\nready_timeout_s = '60'\n[[service]]\nname = 'sim'\n",
                     "ready_timeout_s must be a positive number, got '60'"),
    "timeout_nan": ("[launcher]\nready_timeout_s = nan\n[[service]]\nname = 'sim'\n",
                    "ready_timeout_s must be a positive number, got nan"),
    "timeout_inf": ("[launcher]\nready_timeout_s = inf\n[[service]]\nname = 'sim'\n",
                    "ready_timeout_s must be a positive number, got inf"),
    "timeout_bool": ("[launcher]\nready_timeout_s = true\n[[service]]\nname = 'sim'\n",
                     "ready_timeout_s must be a positive number, got True"),
    "launcher_type": ("launcher = 3\n[[service]]\nname = 'sim'\n", "[launcher] must be a table"),
    "launcher_key": ("[launcher]\nlisen = 'tcp/127.0.0.1:7447'\n[[service]]\nname = 'sim'\n",
                     "[launcher] unknown key(s) ['lisen']; valid: listen, ready_timeout_s"),
    "section": ("[services]\nname = 'sim'\n", "unknown section(s) ['services']"),
    "service_type": ("service = 'sim'\n", "service must be [[service]] tables, got str"),
    "service_table": ("[service]\nname = 'sim'\n", "service must be [[service]] tables, got dict"),
    "entry_type": ("service = [1]\n", "[[service]] #1 must be a table"),
    "entry_key": ("[[service]]\nname = 'sim'\nargv = []\n",
                  "[[service]] #1: unknown key(s) ['argv']; valid: name, args, required"),
    "name_type": ("[[service]]\nname = ['sim']\n", "unknown service ['sim']"),
    "args_type": ("[[service]]\nname = 'sim'\nargs = '--seed 1'\n",
                  "[[service]] #1 (sim): args must be a list of strings"),
    "args_items": ("[[service]]\nname = 'sim'\nargs = ['--seed', 1]\n",
                   "args must be a list of strings"),
    "required_type": ("[[service]]\nname = 'sim'\nrequired = 'yes'\n",
                      "required must be true or false"),
    "no_sim": ("[[service]]\nname = 'planner'\n", "the stack needs a sim service"),
    "twice": ("[[service]]\nname = 'sim'\n[[service]]\nname = 'sim'\n", "listed twice"),
    "toml": ("[launcher\n", "not valid TOML"),
}


@pytest.mark.parametrize("case", list(STACKS))
def test_bad_stack_file_is_one_line(case: str, tmp_path: Path) -> None:
    text, expected = STACKS[case]
    with pytest.raises(StackError) as err:
        stackmod.parse(text, "stack.toml")
    message = one_line(str(err.value))
    assert message.startswith("stack.toml: ") and expected in message, message
    path = tmp_path / "stack.toml"
    path.write_text(text)
    with pytest.raises(StackError, match="stack.toml"):
        stackmod.load(path)


# ------------------------------------------------------------------- scenario overrides
SCENARIO_OVERRIDES = [
    ({"vehicles_count": "50"}, "vehicles_count='50' is not a number"),
    ({"vehicles_count": None}, "is not a number"),
    ({"vehicles_count": [50]}, "is not a number"),
    ({"lanes_count": True}, "lanes_count=True is not a number"),
    ({"lanes_count": 2.5}, "lanes_count=2.5 must be an integer"),
    ({"vehicles_count": math.inf}, "vehicles_count=inf out of range [0, 200]"),
    ({"vehicles_count": math.nan}, "vehicles_count=nan out of range"),
    ({"duration": -math.inf}, "duration=-inf out of range"),
    ({"vehicles_density": math.nan}, "vehicles_density=nan out of range"),
    ({"duration": 10**400}, "out of range"),
    ({"duration": "30"}, "is not a number"),
    ({"ego_spacing": {"m": 1}}, "is not a number"),
    ({"density": 2.0}, "unknown scenario option 'density'; valid: duration, ego_spacing"),
]


@pytest.mark.parametrize(("overrides", "expected"), SCENARIO_OVERRIDES)
def test_bad_scenario_override_is_one_line(overrides: dict, expected: str) -> None:
    for name in SCENARIOS:
        with pytest.raises(ScenarioError) as err:
            get_scenario(name, **overrides)
        message = one_line(str(err.value))
        assert expected in message, message
    with pytest.raises(ScenarioError, match="unknown scenario 'highway'; valid: "):
        get_scenario("highway")
    assert get_scenario("merge", vehicles_count=10.0).overrides["vehicles_count"] == 10
