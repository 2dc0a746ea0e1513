"""YAML input hardening (issue 15, class 6): each hostile document or file is one short
line naming the field, the line and the limit, before anything runs.

Real files in tmp_path and the real CLI (main(), and once a subprocess); the limits are
drake_arm.yaml_input's. Bad values of the fields themselves are test_validation.py's.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from drake_arm.cli import main
from drake_arm.scenario import Scenario, ScenarioError, load_scenario, loads_scenario
from drake_arm.yaml_input import (
    MAX_YAML_ALIASES,
    MAX_YAML_BYTES,
    MAX_YAML_DEPTH,
    MAX_YAML_VALUES,
    parse_yaml,
)

ROOT = Path(__file__).resolve().parent.parent
SHORT = 420  # characters: no error line may be longer (an unknown key lists ~20 keys)


def _error(data: str) -> str:
    with pytest.raises(ScenarioError) as info:
        loads_scenario(data)
    message = str(info.value)
    assert "\n" not in message and len(message) < SHORT, message
    return message


def _laughs(levels: int) -> str:
    """The "billion laughs": level k is a list of nine aliases of level k - 1."""
    text = 'a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n'
    for k in range(1, levels):
        name, previous = chr(ord("a") + k), chr(ord("a") + k - 1)
        text += f"{name}: &{name} [{', '.join([f'*{previous}'] * 9)}]\n"
    return text


# --- duplicate keys ------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, where, line, first",
    [
        ("name: a\nduration: 1\nname: b\n", "name", 3, 1),
        ("controller:\n  dt: 0.1\n  horizon: 3\n  dt: 0.2\n", "controller.dt", 4, 2),
        (
            "faults:\n  torque_pulses:\n    - start: 1\n      torque: [1, 1]\n      start: 2\n",
            "faults.torque_pulses[0].start",
            5,
            3,
        ),
        ('controller: {"dt": 0.1, dt: 0.2}\n', "controller.dt", 1, 1),  # quoted or not
    ],
)
def test_a_duplicate_key_at_any_depth_names_both_lines(text, where, line, first):
    assert _error(text) == (
        f"scenario: duplicate key '{where}' at line {line} (first at line {first}): "
        "give each key once"
    )


def test_a_merge_key_is_not_a_duplicate_and_its_keys_are_overridden():
    scenario = loads_scenario(
        "_gains: &g {dt: 0.01, kp: 300, kd: [20, 30]}\n"
        "controller: !PidSpec {<<: *g, kp: 200}\nduration: 1\n"
    )
    assert scenario.controller.kp == [200.0]
    assert scenario.controller.kd == [20.0, 30.0]
    assert scenario.controller.dt == 0.01


# --- aliases and size ----------------------------------------------------------------


def test_an_alias_bomb_is_refused_while_it_is_read(tmp_path):
    bomb = tmp_path / "lol.yaml"
    bomb.write_text(_laughs(9))  # 9**9 = 387 million strings expanded
    assert bomb.stat().st_size < 500
    with pytest.raises(ScenarioError) as info:
        load_scenario(bomb)
    # Levels 1 to 4 (lines 1 to 4) have 8,306 values with their keys, level 4 alone 7,381:
    # the first alias of level 5 passes 10,000.
    assert str(info.value) == (
        f"{bomb}: the document has more than 10,000 values (aliases expanded) at line 5, "
        "column 8: a scenario may have at most 10,000"
    )
    assert MAX_YAML_VALUES == 10_000


def test_aliases_are_counted_and_may_not_contain_themselves():
    uses = ", ".join(["*x"] * (MAX_YAML_ALIASES + 1))
    message = _error(f"_x: &x 1\nname: [{uses}]\n")
    column = len("name: [") + 4 * MAX_YAML_ALIASES + 1
    assert message == (
        f"scenario: more than 100 aliases (the last *x at line 2, column {column}): "
        "a scenario may use at most 100"
    )
    assert _error("faults: &f {torque_pulses: [*f]}\n") == (
        "scenario: the alias *f at line 1, column 29 is inside the node it names "
        "(a recursive alias): not allowed"
    )


def test_aliases_within_the_limits_still_work():
    scenario = loads_scenario(
        "_gains: &g [300.0, 250.0]\ncontroller: !PidSpec {kp: *g, ki: *g, dt: 0.01}\n"
        "duration: 1\n"
    )
    assert scenario.controller.kp == scenario.controller.ki == [300.0, 250.0]


def test_a_file_larger_than_the_limit_is_refused_before_parsing(tmp_path):
    big = tmp_path / "big.yaml"
    big.write_bytes(b"name: x\n" + b"#" * MAX_YAML_BYTES)
    with pytest.raises(ScenarioError) as info:
        load_scenario(big)
    size = f"{MAX_YAML_BYTES + 8:,}"
    assert str(info.value) == (
        f"scenario file '{big}': the file is {size} bytes: a scenario file may be at most "
        "262,144 bytes (256 KiB)"
    )
    assert _error("#" * MAX_YAML_BYTES + "\nname: x\n").startswith(
        f"scenario: the file is {MAX_YAML_BYTES + 9:,} bytes: "
    )
    # At the limit the file is read: a comment of MAX_YAML_BYTES - 20 bytes and a name.
    big.write_bytes(b"#" * (MAX_YAML_BYTES - 20) + b"\nname: at_the_limit\n")
    assert big.stat().st_size <= MAX_YAML_BYTES
    assert load_scenario(big).name == "at_the_limit"


def test_an_integer_longer_than_the_limit_is_refused_before_it_is_computed():
    # YAML 1.1 reads 1:2:3 as base 60: PyYAML's loop over 100,000 parts takes minutes.
    parts = ":".join(["1"] * 100_000)
    assert _error(f"duration: 1\nseed: {parts}\n") == (
        "scenario: the integer at line 2, column 7 has 199,999 characters: a scenario's "
        "integers have at most 100"
    )
    assert loads_scenario("seed: 1:00\nduration: 1\n").seed == 60  # as PyYAML reads it


# --- nesting -------------------------------------------------------------------------


def test_deep_nesting_is_refused_at_the_depth_limit():
    message = _error("name: " + "[" * 20_000 + "]" * 20_000 + "\n")
    # The mapping is level 1, the first list level 2: level 33 opens at column 6 + 32.
    assert message == (
        "scenario: the document nests deeper than 32 levels at line 1, column 38: "
        "a scenario may nest at most 32"
    )
    assert parse_yaml("[" * MAX_YAML_DEPTH + "]" * MAX_YAML_DEPTH) == eval(
        "[" * MAX_YAML_DEPTH + "]" * MAX_YAML_DEPTH
    )
    with pytest.raises(ValueError, match="deeper than 32 levels at line 1, column 33"):
        parse_yaml("[" * (MAX_YAML_DEPTH + 1) + "]" * (MAX_YAML_DEPTH + 1))


# --- syntax errors -------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        ("name: a\n  b: c\n", "not valid YAML at line 2, column 4: mapping values are not allowed"),
        (
            "controller: {Q: [1,\n",
            "not valid YAML at line 2, column 1: expected the node content, but found "
            "'<stream end>' (while parsing a flow node at line 2, column 1)",
        ),
        (
            "name: a\n\tduration: 1\n",  # a tab as indentation
            "not valid YAML at line 2, column 1: found character '\\t' that cannot start any "
            "token (while scanning for the next token)",
        ),
        ("name: *nowhere\n", "not valid YAML at line 1, column 7: found undefined alias"),
        ("name: a\x01\n", "not valid YAML at line 1, column 8: character #x0001"),
        (
            "name: a\n---\nname: b\n",
            "not valid YAML at line 2, column 1: expected a single document in the stream, but "
            "found another document",
        ),
    ],
)
def test_a_syntax_error_says_what_and_where(text, expected):
    assert _error(text).startswith(f"scenario: {expected}")


# --- tags ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        ("arm: !Foo {M1: 2}\n", "arm: the tag !Foo is not allowed: arm takes no tag (its type "
         "is ArmSpec)"),
        ("reference: !Bar {}\n", "reference: the tag !Bar is not allowed: reference takes no "
         "tag (its type is SinusoidSpec)"),
        ("faults: {plant_arm: !PidSpec {}}\n", "faults.plant_arm: the tag !PidSpec is not "
         "allowed: faults.plant_arm takes no tag (its type is ArmSpec)"),
        ("controller: !!python/object:os.system {}\n", "controller: the tag "
         "!!python/object:os.system is not allowed: choose one of !NmpcSpec, !PidSpec"),
        ("duration: !Foo 3\n", "duration: the tag !Foo on a value at line 1, column 11 is not "
         "allowed"),
        ("controller: {R: !Foo [1, 2]}\n", "controller.R: the tag !Foo on a list at line 1, "
         "column 17 is not allowed"),
    ],
)  # fmt: skip
def test_a_wrong_tag_is_named_with_the_allowed_ones(text, expected):
    assert _error(text).startswith(f"scenario: {expected}")


def test_a_key_written_as_tag_is_an_unknown_key_not_a_tag():
    message = _error("controller: {_tag: '!PidSpec', dt: 0.01}\n")
    assert message.startswith(
        "scenario: unknown key 'controller._tag' in NmpcSpec: allowed keys are horizon, dt,"
    )
    # The same key beside a real tag is unknown too; the real tag keeps working.
    assert "unknown key 'controller._tag' in PidSpec" in _error(
        "controller: !PidSpec {_tag: '!NmpcSpec'}\n"
    )
    assert loads_scenario("controller: !PidSpec {dt: 0.01}\n").controller.kind == "pid"
    # A field's own type as its tag is allowed (and means nothing more).
    assert loads_scenario("arm: !ArmSpec {M1: 2}\nplant: lagrange\n").arm.M1 == 2.0


# --- files that are not scenario files -----------------------------------------------


def _cli_error(scenario: str, tmp_path, capsys) -> str:
    assert main(["run", "--scenario", scenario, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert not (tmp_path / "o").exists()
    return lines[0]


def test_a_scenario_that_is_not_a_regular_file_says_what_it_is(tmp_path, capsys):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)  # opening it would wait for a writer: it is never opened
    folder = tmp_path / "folder.yaml"
    folder.mkdir()
    for path, what in [
        (str(folder), "is a directory: give a YAML file"),
        ("/dev/null", "is not a regular file (it is a character device): give a YAML file"),
        (str(fifo), "is not a regular file (it is a named pipe): give a YAML file"),
        (str(tmp_path / "missing.yaml"), "does not exist"),
    ]:
        line = _cli_error(path, tmp_path, capsys)
        assert line == f"drake-arm: error: scenario file '{path}' {what}"
    line = _cli_error("", tmp_path, capsys)
    assert line.endswith("argument --scenario: '' is not allowed: give a scenario YAML file")


def test_an_unreadable_scenario_says_permission_denied(tmp_path, capsys):
    if os.geteuid() != 0:
        path = tmp_path / "secret.yaml"
        path.write_text("name: x\n")
        path.chmod(0)
    else:  # root reads any mode; the kernel refuses even root a write-only sysctl
        path = Path("/proc/sys/vm/drop_caches")
        try:
            path.open("rb").close()
            pytest.skip("no file here that this user cannot read")
        except PermissionError:
            pass
        except OSError:
            pytest.skip("no /proc/sys/vm/drop_caches")
    line = _cli_error(str(path), tmp_path, capsys)
    assert line == f"drake-arm: error: scenario file '{path}' cannot be read: permission denied"


def test_a_scenario_that_is_not_utf8_names_the_byte(tmp_path):
    path = tmp_path / "latin1.yaml"
    path.write_bytes(b"duration: 1\nname: caf\xe9\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value) == f"{path}: not UTF-8 text: byte 21 (line 2) is b'\\xe9'"


# --- names ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "yaml_name, position, character",
    [
        ('"\\e[31mred\\e[0m"', 1, "'\\x1b' (U+001B)"),
        ('"run\\0"', 4, "'\\x00' (U+0000)"),
        ('"two\\nlines"', 4, "'\\n' (U+000A)"),
        ('"tab\\there"', 4, "'\\t' (U+0009)"),
        ('"abc\\u202edcba"', 4, "'\\u202e' (U+202E)"),  # right-to-left override
        ('"a | b"', 3, "'|' (U+007C)"),  # a column of table.md
    ],
)
def test_a_name_with_control_characters_is_refused(yaml_name, position, character):
    message = _error(f"name: {yaml_name}\n")
    assert message.startswith("scenario: Scenario.name = ")
    assert f"is not allowed: its character {position} is {character}; a name is 1 to 100 " in (
        message
    )


def test_names_the_project_uses_are_allowed():
    for name in ["default", "nmpc_dt0.01", "NMPC dt=0.01", "pid_10pct_payload", "θ-Regler (2)"]:
        assert loads_scenario(f"name: {name!r}\nduration: 1\n").name == name
    with pytest.raises(ValueError, match=r"Scenario.name = '   ' is not allowed"):
        Scenario(name="   ")
    with pytest.raises(ValueError, match="it has 101 characters; a name is 1 to 100"):
        Scenario(name="x" * 101)
    with pytest.raises(ValueError, match=r"its character 2 is '\\r' \(U\+000D\)"):
        Scenario(name="a\rb")


# --- every message is short ----------------------------------------------------------


def test_errors_quote_at_most_a_short_part_of_a_value():
    long = "x" * 50_000
    assert _error(f"controller: {{Q: {long}}}\n").startswith("scenario: controller.Q = 'xxx")
    assert _error(f"{long[:1000]}: 1\n").startswith("scenario: unknown key 'xxx")
    assert _error(f"controller: !{long} {{}}\n").startswith("scenario: controller: the tag !xxx")
    many = ", ".join(["0.5"] * 5000)
    assert "Scenario.initial_state" in _error(f"initial_state: [{many}]\n")


@pytest.mark.parametrize(
    "text, expected",
    [
        ('? "a\\nb"\n: 1\n? "a\\nb"\n: 2\n', "duplicate key 'a\\nb' at line 3 (first at line 1)"),
        ("controller: !foo%0Abar {}\n", "controller: the tag !foo\\nbar is not allowed"),
        ("controller: {a\\e: !x%1B 3}\n", "controller.a\\e: the tag !x\\x1b on a value at"),
        ('model: "\\e[31mred.urdf"\n', "model file not found: "),  # the net: any message
    ],
)
def test_no_error_line_carries_a_control_character(text, expected):
    message = _error(text)
    assert message.isprintable() and message.startswith(f"scenario: {expected}"), message


def test_the_cli_reports_an_alias_bomb_in_one_line(tmp_path):
    bomb = tmp_path / "lol.yaml"
    bomb.write_text(_laughs(9))
    process = subprocess.run(
        [sys.executable, "-m", "drake_arm.cli", "run", "--scenario", str(bomb), "--quiet"],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert process.returncode == 2, process.stderr
    assert process.stderr == (
        f"drake-arm: error: {bomb}: the document has more than 10,000 values (aliases "
        "expanded) at line 5, column 8: a scenario may have at most 10,000\n"
    )
    assert not (tmp_path / "out").exists()
