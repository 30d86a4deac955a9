"""Scenario TOML loader and system checks: errors name the file and the line, before any FMU
is instantiated."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from cosim.errors import InputError
from cosim.model.scenario import find_line, load_scenario

BASE = """
[experiment]
start = 0.0
stop = 0.01
step = 1e-4

[units.motor]
fmu = "{fmus}/StepperMotor.fmu"

[units.hd]
fmu = "{fmus}/HarmonicDrive.fmu"

[[bonds]]
from = "motor"
to = "hd"
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def error_of(path: Path) -> InputError:
    with pytest.raises(InputError) as info:
        sc = load_scenario(path)
        from cosim.model.system import System

        System(sc)
    return info.value


def test_valid_scenario_loads_and_expands_bonds(tmp_path, all_fmus):
    sc = load_scenario(write(tmp_path, BASE.format(fmus=all_fmus)))
    labels = [c.label for c in sc.connections]
    assert labels == ["motor.shaft_out_phi -> hd.shaft_in_phi", "motor.shaft_out_w -> hd.shaft_in_w",
                      "hd.shaft_in_tau -> motor.shaft_out_tau"]
    # each connection carries its direction, kind and bond; the Bond its explicit variables
    assert [(c.direction, c.kind, c.bond) for c in sc.connections] == [
        ("forward", "mechanical motion", "motor-hd"), ("forward", "mechanical motion", "motor-hd"),
        ("backward", "mechanical torque", "motor-hd")]
    from cosim.model.system import System

    (bond,) = System(sc).bonds
    assert (bond.name, bond.kind, bond.up, bond.down, bond.up_flow, bond.down_flow, bond.down_effort,
            bond.up_effort, bond.position) == ("motor-hd", "mechanical", "motor", "hd", "shaft_out_w", "shaft_in_w",
                                               "shaft_in_tau", "shaft_out_tau", "shaft_out_phi")


def test_bond_ends_may_name_their_ports(tmp_path, all_fmus):
    text = BASE.format(fmus=all_fmus).replace('from = "motor"\nto = "hd"',
                                              'from = "motor.shaft_out"\nto = "hd.shaft_in"')
    labels = [c.label for c in load_scenario(write(tmp_path, text)).connections]
    assert labels[1] == "motor.shaft_out_w -> hd.shaft_in_w"
    err = error_of(write(tmp_path, text.replace('"hd.shaft_in"', '"hd.shaft_middle"'), "b.toml"))
    assert "unit 'hd' has no shaft port 'shaft_middle' (its shaft ports: shaft_in, shaft_out)" in str(err)
    assert err.line == 13  # the [[bonds]] header
    err = error_of(write(tmp_path, text.replace('to = "hd.shaft_in"', 'to = "hd.shaft_in"\nkind = "coils"'), "c.toml"))
    assert "only a shaft bond names its port" in str(err)


def test_plain_connections_between_ports_form_the_bond(tmp_path, all_fmus):
    """A scenario written connection by connection (as the correlation writes it) keeps its bond."""
    from cosim.model.system import System

    conns = "".join(f'[[connections]]\nfrom = "{a}"\nto = "{b}"\n' for a, b in [
        ("motor.shaft_out_phi", "hd.shaft_in_phi"), ("motor.shaft_out_w", "hd.shaft_in_w"),
        ("hd.shaft_in_tau", "motor.shaft_out_tau")])
    text = BASE.format(fmus=all_fmus).split("[[bonds]]")[0] + conns
    system = System(load_scenario(write(tmp_path, text)))
    assert [b.name for b in system.bonds] == ["motor-hd"]
    assert [c.direction for c in system.connections] == ["forward", "forward", "backward"]


@pytest.mark.parametrize("snippet, message, line", [
    ("[experiment]\nstep = -1e-4\n", "step must be positive", 3),
    ("[experiment]\nstart = 1.0\nstop = 0.5\n", "must be after start", 4),
    ("[experiment]\nalgoritm = 'jacobi'\n", "did you mean 'algorithm'", 3),
    ("[experiment]\nalgorithm = 'leapfrog'\n", "choose from", 3),
    ("[experiment]\nstep = 'fast'\n", "must be a number", 3),
])
def test_experiment_errors_name_file_and_line(tmp_path, snippet, message, line):
    p = write(tmp_path, "\n" + snippet + "[units.a]\nfmu = 'x.fmu'\n")
    err = error_of(p)
    assert message in str(err)
    assert err.file == str(p)
    assert err.line == line, str(err)


def test_toml_syntax_error_has_line(tmp_path):
    p = write(tmp_path, "[experiment]\nstop = = 2\n")
    err = error_of(p)
    assert err.line == 2 and "syntax" in str(err)


def test_unknown_unit_in_connection_suggests(tmp_path, all_fmus):
    text = BASE.format(fmus=all_fmus) + '\n[[connections]]\nfrom = "motr.housing_tz"\nto = "hd.shaft_in_w"\n'
    err = error_of(write(tmp_path, text))
    assert "unknown unit 'motr'" in str(err) and "did you mean 'motor'" in str(err)
    assert err.line == text.splitlines().index("[[connections]]") + 1


def test_unknown_variable_suggests(tmp_path, all_fmus):
    text = BASE.format(fmus=all_fmus) + "[units.hd.parameters]\nstifness = 1.0\n"
    err = error_of(write(tmp_path, text))
    assert "no variable 'stifness'" in str(err) and "did you mean 'stiffness'" in str(err)
    assert err.line == len(text.splitlines())


def test_causality_and_duplicate_connection(tmp_path, all_fmus):
    bad = BASE.format(fmus=all_fmus) + '\n[[connections]]\nfrom = "hd.shaft_in_w"\nto = "motor.coil1_v"\n'
    assert "not an output" in str(error_of(write(tmp_path, bad)))
    dup = BASE.format(fmus=all_fmus) + '\n[[connections]]\nfrom = "hd.shaft_out_w"\nto = "hd.shaft_in_w"\n'
    assert "connected twice" in str(error_of(write(tmp_path, dup, "d.toml")))


def test_unit_mismatch_needs_a_transformation(tmp_path, all_fmus):
    text = BASE.format(fmus=all_fmus) + '\n[[connections]]\nfrom = "motor.coil1_i"\nto = "hd.shaft_out_tau"\n'
    err = error_of(write(tmp_path, text))
    assert "unit mismatch 'A' -> 'N.m'" in str(err)
    ok = text.replace('to = "hd.shaft_out_tau"\n', 'to = "hd.shaft_out_tau"\nfactor = 0.5\n')
    from cosim.model.system import System

    System(load_scenario(write(tmp_path, ok, "ok.toml")))  # a declared transformation converts


def test_parameter_type_errors(tmp_path, all_fmus):
    text = BASE.format(fmus=all_fmus) + "[units.hd.parameters]\nratio = 160.5\n"
    assert "is Integer" in str(error_of(write(tmp_path, text)))
    text = BASE.format(fmus=all_fmus) + "[units.hd.parameters]\nshaft_out_phi = 1.0\n"
    assert "not a parameter" in str(error_of(write(tmp_path, text, "b.toml")))


def test_missing_fmu_is_named(tmp_path):
    text = BASE.format(fmus=tmp_path / "nowhere")
    err = error_of(write(tmp_path, text))
    assert "FMU" in str(err) and "not found" in str(err) and err.line == 8


def test_algebraic_loop_is_reported(tmp_path, all_fmus):
    # two slip rings whose torque outputs feed each other's torque inputs directly
    text = f"""
    [units.a]
    fmu = "{all_fmus}/SlipRing.fmu"
    [units.b]
    fmu = "{all_fmus}/SlipRing.fmu"
    [[connections]]
    from = "a.shaft_in_tau"
    to = "b.shaft_out_tau"
    [[connections]]
    from = "b.shaft_in_tau"
    to = "a.shaft_out_tau"
    """
    err = error_of(write(tmp_path, text))
    assert "algebraic loop" in str(err) and "a" in str(err) and "b" in str(err)
    # it used to advise the iterative algorithm, which refuses the same scenario
    assert "use the iterative algorithm" not in str(err) and "under every algorithm" in str(err)


def test_find_line_locates_nested_keys():
    text = "[a]\nx = 1\n[units.m.parameters]\ny = 2\nz = 3\n"
    assert find_line(text, "units", "m", "parameters", "z") == 5
    assert find_line(text, "a", "x") == 2
