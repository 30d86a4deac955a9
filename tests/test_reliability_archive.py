"""Hostile or broken FMU archives (issue #8): each is refused with one line naming the FMU and
the problem, before anything is extracted outside a private temporary folder.

Every archive is built here from a real FMU (``build_fmu("SlipRing")``) with zipfile, and
some of them lie in their zip headers (:func:`fixtures_hostile.forge_header`)."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from conftest import ROOT
from fixtures_hostile import (
    C_GUID,
    build_c_fmu,
    forge_header,
    model_description,
    rewrite_fmu,
    symlink_info,
)

from cosim.errors import InputError
from cosim.fmi import archive as fmu_archive
from cosim.fmi.unit import Unit


@pytest.fixture(scope="module")
def ring(build_fmu) -> Path:
    return build_fmu("SlipRing")


def refused(fmu: Path, *phrases: str) -> str:
    """Unit(fmu) raises an InputError: one line, names the FMU, contains the phrases."""
    with pytest.raises(InputError) as info:
        Unit("u", fmu)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert msg.startswith(str(fmu)), msg
    for p in phrases:
        assert p in msg, msg
    return msg


def nothing_escaped(tmp_path: Path, sandbox: Path) -> None:
    assert list(sandbox.iterdir()) == [], "the private extraction folder was not removed"
    leaked = [p for p in tmp_path.rglob("evil*") if p.suffix != ".fmu"]
    assert leaked == [], leaked


# --- path traversal, absolute paths, links ---------------------------------------------
def traversal_entries(tmp_path: Path) -> list[tuple[str, zipfile.ZipInfo | str, str]]:
    dev = zipfile.ZipInfo("resources/evil_device")
    dev.external_attr = (stat.S_IFCHR | 0o644) << 16
    return [
        ("dotdot", "../evil.txt", "path traversal"),
        ("nested dotdot", "resources/../../evil.txt", "path traversal"),
        ("deep dotdot", "resources/a/../../../evil.txt", "path traversal"),
        ("backslash dotdot", "..\\evil.txt", "path traversal"),
        ("backslash nested", "resources\\..\\..\\evil.txt", "path traversal"),
        ("absolute", f"{tmp_path}/evil_abs.txt", "absolute path"),
        ("etc", "/etc/evil.txt", "absolute path"),
        ("drive letter", "C:\\evil.txt", "absolute path"),
        ("drive slash", "C:/evil.txt", "absolute path"),
        ("unc", "\\\\server\\share\\evil.txt", "absolute path"),
        ("symlink", symlink_info("resources/evil_link"), "symbolic link"),
        ("device", dev, "not a regular file"),
    ]


CASES = [c[0] for c in traversal_entries(Path("/x"))]


@pytest.mark.parametrize("case", CASES)
def test_traversal_and_links_are_refused_before_extraction(ring, tmp_path, sandbox, case):
    _, entry, phrase = next(c for c in traversal_entries(tmp_path) if c[0] == case)
    data = b"../../../../../../etc" if isinstance(entry, zipfile.ZipInfo) and case == "symlink" else b"pwned"
    fmu = rewrite_fmu(ring, tmp_path / "evil.fmu", add=[(entry, data)])
    refused(fmu, phrase)
    with pytest.raises(InputError) as info:
        fmu_archive.safe_extract(fmu)
    assert phrase in str(info.value)
    nothing_escaped(tmp_path, sandbox)


def test_extraction_checks_paths_again_even_if_the_table_check_is_bypassed(ring, tmp_path, sandbox,
                                                                           monkeypatch):
    # defence in depth: every destination is resolved and must stay inside the private folder
    monkeypatch.setattr(fmu_archive, "check_archive", lambda fmu: zipfile.ZipFile(fmu).infolist())
    for name in ("../evil1.txt", "resources/../../evil2.txt", f"{tmp_path}/evil3.txt"):
        fmu = rewrite_fmu(ring, tmp_path / "evil.fmu", add=[(name, b"pwned")])
        with pytest.raises(InputError, match="leaves the extraction folder"):
            fmu_archive.safe_extract(fmu)
        nothing_escaped(tmp_path, sandbox)


def test_symlink_then_write_through_it_is_refused(ring, tmp_path, sandbox):
    outside = tmp_path / "outside"
    outside.mkdir()
    fmu = rewrite_fmu(ring, tmp_path / "evil.fmu", add=[(symlink_info("resources/d"), str(outside).encode()),
                                                        ("resources/d/evil.txt", b"pwned")])
    refused(fmu, "symbolic link")
    assert list(outside.iterdir()) == []
    nothing_escaped(tmp_path, sandbox)


def test_good_fmu_extracts_into_a_private_folder_that_free_removes(ring, sandbox):
    u = Unit("ring", ring)
    u.instantiate()
    folder = u._dir
    assert folder.parent == sandbox and stat.S_IMODE(folder.stat().st_mode) == 0o700
    so = folder / "binaries" / "linux64" / "SlipRing.so"
    assert so.is_file() and not so.is_symlink()
    u.free()
    assert u._fmu is None and not folder.exists()
    assert list(sandbox.iterdir()) == []


# --- zip bombs and lying archives --------------------------------------------------------
def test_zip_bomb_by_compression_ratio(ring, tmp_path, sandbox):
    fmu = rewrite_fmu(ring, tmp_path / "bomb.fmu", add=[("resources/bomb.bin", bytes(40 << 20))])
    assert fmu.stat().st_size < 2 << 20
    refused(fmu, "resources/bomb.bin", "compression ratio", "zip bomb")
    nothing_escaped(tmp_path, sandbox)


def test_entry_declaring_more_than_the_limit(ring, tmp_path):
    fmu = rewrite_fmu(ring, tmp_path / "huge.fmu", add=[("resources/huge.bin", b"x" * 100)])
    forge_header(fmu, "resources/huge.bin", size=3 << 30)
    refused(fmu, "resources/huge.bin", f"expands to {3 << 30} bytes", f"limit {fmu_archive.MAX_ENTRY_BYTES}")


def test_total_size_and_entry_count_limits(ring, tmp_path, monkeypatch):
    monkeypatch.setattr(fmu_archive, "MAX_TOTAL_BYTES", 100_000)
    refused(ring, "archive expands to", "limit 100000")
    monkeypatch.undo()
    monkeypatch.setattr(fmu_archive, "MAX_ENTRIES", 5)
    refused(ring, "entries (limit 5)")


def test_entry_larger_than_declared_fails_extraction_cleanly(ring, tmp_path, sandbox):
    fmu = rewrite_fmu(ring, tmp_path / "liar.fmu", add=[("resources/liar.bin", b"y" * 5000)])
    forge_header(fmu, "resources/liar.bin", size=100)  # declares 100 bytes, holds 5000
    with pytest.raises(InputError) as info:
        fmu_archive.safe_extract(fmu)
    assert str(info.value).startswith(str(fmu)) and "cannot extract" in str(info.value)
    nothing_escaped(tmp_path, sandbox)


def test_encrypted_unknown_compression_and_duplicate_entries(ring, tmp_path):
    enc = rewrite_fmu(ring, tmp_path / "enc.fmu")
    forge_header(enc, "resources/slavemodule.txt", flags=0x1)
    refused(enc, "resources/slavemodule.txt", "encrypted")
    odd = rewrite_fmu(ring, tmp_path / "odd.fmu")
    forge_header(odd, "resources/slavemodule.txt", method=99)
    refused(odd, "unsupported compression method 99")
    dup = rewrite_fmu(ring, tmp_path / "dup.fmu", add=[("modelDescription.xml", b"<fmiModelDescription/>")])
    refused(dup, "'modelDescription.xml' appears twice")


@pytest.mark.parametrize("content, phrase", [
    (b"", "not an FMU (zip) archive"),
    (b"PK\x03\x04 this is not really a zip", "not an FMU (zip) archive"),
    (b"\x7fELF" + bytes(200), "not an FMU (zip) archive"),
])
def test_not_a_zip(tmp_path, content, phrase):
    fmu = tmp_path / "junk.fmu"
    fmu.write_bytes(content)
    refused(fmu, phrase)


def test_truncated_and_incomplete_archives(ring, tmp_path):
    half = tmp_path / "half.fmu"
    half.write_bytes(ring.read_bytes()[: ring.stat().st_size // 2])
    refused(half, "not an FMU (zip) archive")
    nomd = rewrite_fmu(ring, tmp_path / "nomd.fmu", drop=["modelDescription.xml"])
    refused(nomd, "no modelDescription.xml")
    refused(tmp_path / "absent.fmu", "FMU file not found")


# --- modelDescription.xml: entities, malformed, schema-invalid -----------------------------
def with_md(ring: Path, tmp_path: Path, xml: str | bytes, name: str = "md.fmu") -> Path:
    data = xml.encode() if isinstance(xml, str) else xml
    return rewrite_fmu(ring, tmp_path / name, replace={"modelDescription.xml": data})


def with_doctype(ring: Path, dtd: str, use: str = "") -> str:
    head, rest = model_description(ring).split("\n", 1)
    rest = rest.replace('description="', f'description="{use}', 1)
    return f"{head}\n<!DOCTYPE fmiModelDescription [{dtd}]>\n{rest}"


def billion_laughs() -> str:
    ents = ['<!ENTITY lol0 "lol">'] + [f'<!ENTITY lol{i} "{("&lol" + str(i - 1) + ";") * 10}">'
                                       for i in range(1, 10)]
    return "".join(ents)


@pytest.mark.parametrize("case", ["billion laughs", "external file", "external url", "parameter entity",
                                  "internal entity", "doctype only", "utf-16 doctype"])
def test_entity_declarations_are_refused_before_fmpy_parses(ring, tmp_path, monkeypatch, case):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP SECRET")
    xml = {
        "billion laughs": lambda: with_doctype(ring, billion_laughs(), "&lol9;"),
        "external file": lambda: with_doctype(ring, f'<!ENTITY xxe SYSTEM "file://{secret}">', "&xxe;"),
        "external url": lambda: with_doctype(ring, '<!ENTITY xxe SYSTEM "http://127.0.0.1:9/x">', "&xxe;"),
        "parameter entity": lambda: with_doctype(ring, f'<!ENTITY % p SYSTEM "file://{secret}"> %p;'),
        "internal entity": lambda: with_doctype(ring, '<!ENTITY a "INJECTED">', "&a;"),
        "doctype only": lambda: with_doctype(ring, ""),
        "utf-16 doctype": lambda: with_doctype(ring, '<!ENTITY a "INJECTED">', "&a;").replace(
            'encoding="UTF-8"', 'encoding="UTF-16"').encode("utf-16"),
    }[case]()
    fmu = with_md(ring, tmp_path, xml)

    def fmpy_must_not_parse(*a, **k):
        raise AssertionError("fmpy parsed a modelDescription with a DOCTYPE")

    monkeypatch.setattr("cosim.fmi.description.read_model_description", fmpy_must_not_parse)
    msg = refused(fmu, "DOCTYPE or ENTITY")
    assert "SECRET" not in msg


def test_fmpy_alone_would_expand_internal_entities(ring, tmp_path):
    # why the hardened pre-parse exists: lxml's default parser (used by fmpy) substitutes them
    from fmpy import read_model_description

    fmu = with_md(ring, tmp_path, with_doctype(ring, '<!ENTITY a "INJECTED ">', "&a;"))
    assert read_model_description(str(fmu), validate=False).description.startswith("INJECTED")


@pytest.mark.parametrize("mutate, phrases", [
    (lambda x: x[: len(x) // 2], ("malformed modelDescription.xml", "line")),
    (lambda x: x.replace("<ModelVariables>", "<ModelVariables><Bogus/>", 1), ("fails the FMI schema",)),
    (lambda x: x.replace(' valueReference="0"', "", 1), ("fails the FMI schema", "valueReference")),
    (lambda x: x.replace('fmiVersion="2.0"', 'fmiVersion="7.1"', 1), ("invalid modelDescription.xml",
                                                                     "Unsupported FMI version")),
    (lambda x: x.replace("fmiModelDescription", "notAnFmu"), ("root element is <notAnFmu>",)),
    (lambda x: x.replace('modelIdentifier="SlipRing"', 'modelIdentifier="../../../tmp/evil"', 1),
     ("modelIdentifier", "not a valid identifier")),
    (lambda x: x.replace("<CoSimulation", "<ModelExchange", 1).replace("canGetAndSetFMUstate", "x", 0),
     ("fails the FMI schema",)),
])
def test_malformed_or_schema_invalid_model_description(ring, tmp_path, mutate, phrases):
    fmu = with_md(ring, tmp_path, mutate(model_description(ring)))
    refused(fmu, *phrases)


def test_schema_error_is_one_line_with_the_count_of_the_others(ring, tmp_path):
    xml = model_description(ring).replace(' valueReference="', ' valueReferenc="')
    msg = refused(with_md(ring, tmp_path, xml), "fails the FMI schema", "more)")
    assert len(msg) < 600


# --- missing binary, wrong GUID -----------------------------------------------------------
def test_missing_binary_for_this_platform(ring, tmp_path):
    fmu = rewrite_fmu(ring, tmp_path / "nobin.fmu", drop=[lambda n: n.startswith("binaries/linux64/")])
    refused(fmu, "no binary for this platform", "binaries/linux64/SlipRing.so missing", "win64 only")
    none = rewrite_fmu(ring, tmp_path / "nobins.fmu", drop=[lambda n: n.startswith("binaries/")])
    refused(none, "no binaries")
    with pytest.raises(InputError, match="binaries/x86_64-linux/SlipRing.so missing"):
        fmu_archive.check_binary(ring, "3.0", "SlipRing")  # FMI 3 platform tuple


def test_wrong_guid_is_refused_by_the_binary_with_a_one_line_error(tmp_path):
    good = build_c_fmu(tmp_path)
    if good is None:
        pytest.skip("no gcc")
    u = Unit("c", good)
    u.instantiate()
    u.free()
    bad = build_c_fmu(tmp_path, guid_in_xml="{00000000-0000-0000-0000-000000000000}", name="wrong.fmu")
    u = Unit("c", bad)  # the archive itself is fine
    with pytest.raises(InputError) as info:
        u.instantiate()
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(bad)) and "cannot instantiate" in msg
    assert f"this binary implements {C_GUID}" in msg  # the FMU's own log message, formatted
    assert u._fmu is None and u._dir is None


def test_hostile_fmu_in_a_scenario_exits_2_from_the_cli(ring, tmp_path):
    box = tmp_path / "tmp"
    box.mkdir()
    fmu = rewrite_fmu(ring, tmp_path / "evil.fmu", add=[("resources/../../evil.txt", b"pwned")])
    sc = tmp_path / "s.toml"
    sc.write_text(f'[experiment]\nstop = 0.01\nstep = 1e-3\n[units.ring]\nfmu = "{fmu}"\n')
    env = {**os.environ, "TMPDIR": str(box)}
    p = subprocess.run([sys.executable, "-m", "cosim", "run", str(sc), "-o", str(tmp_path / "out")],
                       capture_output=True, text=True, env=env, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {sc}:5: units.ring: {fmu}: ")
    assert "path traversal" in lines[0] and "Traceback" not in p.stderr
    assert list(box.iterdir()) == [] and not (tmp_path.parent / "evil.txt").exists()


# --- the one model-description reader (issue 17) ----------------------------------------------------
def test_every_description_reader_is_the_hardened_one(ring, tmp_path, monkeypatch):
    """Roles, motorization parameters and the monolithic reference read through cosim.fmi.description:
    a hostile archive never reaches fmpy's parser, whichever client asks."""
    from cosim.analysis.motorization import unit_parameters
    from cosim.fmi.description import read_description
    from cosim.model.roles import unit_roles
    from cosim.model.scenario import Scenario, UnitSpec
    from cosim.verification.monolithic import params_from_scenario

    fmu = with_md(ring, tmp_path, with_doctype(ring, '<!ENTITY a "INJECTED">', "&a;"))

    def fmpy_must_not_parse(*a, **k):
        raise AssertionError("fmpy parsed a modelDescription with a DOCTYPE")

    monkeypatch.setattr("cosim.fmi.description.read_model_description", fmpy_must_not_parse)
    with pytest.raises(InputError, match="DOCTYPE or ENTITY"):
        read_description(fmu)
    sc = Scenario(tmp_path / "s.toml", None, {"ring": UnitSpec("ring", fmu)}, [], None, 1, {}, {}, "")
    assert unit_roles(sc) == {}  # an unreadable FMU has no role
    assert unit_parameters(sc) == {}
    with pytest.raises(InputError, match="DOCTYPE or ENTITY"):
        params_from_scenario(sc)


def test_typed_start_values_and_the_nominal_rule(ring, tmp_path):
    from cosim.fmi.description import nominal, nominal_values, read_description, typed_start
    from cosim.model.roles import role_of

    d = read_description(ring)
    assert role_of(d) == "slip_ring" and d.model_name == "SlipRing"
    reals = [v.name for v in d.md.modelVariables if v.type == "Real" and v.start is not None]
    assert reals and all(type(d.starts[n]) is float for n in reals)
    p = reals[0]
    assert nominal({}, d, p) == d.starts[p] and nominal({p: 2.5}, d, p) == 2.5
    assert nominal({}, d, "nope", 7) == 7
    values = nominal_values({p: 2.5}, d, ("parameter",))
    assert values[p] == 2.5 and all(d.causality(k) == "parameter" for k in values if k != p)
    assert typed_start("true", "Boolean") is True and typed_start("3", "Int32") == 3
    assert typed_start("1e-3", "Float64") == 1e-3 and typed_start("x", "String") == "x"
    with pytest.raises(InputError, match="start value 'abc' is not a valid Real"):
        typed_start("abc", "Real", "k", ring)


def test_no_module_reads_model_descriptions_around_the_hardened_reader():
    """fmpy's reader is called in cosim/fmi/description.py only.  PENDING: modules being restructured
    by others, to be ported to cosim.fmi.description (then removed from this set)."""
    pending = {"cosim/doe/core.py", "cosim/correlation/loop.py"}
    offenders = []
    for path in (ROOT / "cosim").rglob("*.py"):
        rel = path.relative_to(ROOT).as_posix()
        if rel != "cosim/fmi/description.py" and "read_model_description(" in path.read_text():
            offenders.append(rel)
    assert sorted(offenders) == sorted(pending & set(offenders)), offenders
