"""Bounded resources and experiment checks (issue: nothing lost, nothing mixed).

- an SSP's extraction folder is owned by its scenario and removed on every exit path (it used to
  stay in TMPDIR after every ``cosim run X.ssp``: ``os._exit`` skips ``atexit``);
- an archive of many small entries that each pass the per-entry ratio check is refused as a whole;
- an SSP experiment passes the same checks as a TOML one (step grid, ranges);
- a step that does not divide the run is an error that names both stop times it could be.
"""

from __future__ import annotations

import copy
import pickle
import zipfile
from pathlib import Path

import pytest
from conftest import ROOT, load_with_fmus

from cosim.cli import main
from cosim.errors import InputError
from cosim.fmi import archive as fmu_archive
from cosim.interop.ssp import load_ssp
from cosim.interop.ssp_export import export_ssp
from cosim.model.scenario import on_step_grid


@pytest.fixture(scope="module")
def ssp(all_fmus, tmp_path_factory) -> Path:
    sc = load_with_fmus("motor_fixed_load_microstep.toml", all_fmus, {"experiment.stop": 0.02})
    return export_ssp(sc, tmp_path_factory.mktemp("ssp") / "motor.ssp")


def _rewrite(path: Path, dest: Path, entry: str, edit) -> Path:
    with zipfile.ZipFile(path) as zf:
        items = {i.filename: zf.read(i) for i in zf.infolist()}
    items[entry] = edit(items[entry].decode()).encode()
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zf:
        for k, v in items.items():
            zf.writestr(k, v)
    return dest


def test_ssp_extraction_is_removed_after_run_and_after_refusal(ssp, sandbox, tmp_path):
    assert main(["run", str(ssp), "-o", str(tmp_path / "a"), "--no-progress", "--no-figures"]) == 0
    assert list(sandbox.iterdir()) == []
    # refused after its extraction (a step that does not divide the run): nothing left either
    assert main(["run", str(ssp), "-o", str(tmp_path / "b"), "--step", "3e-5", "--no-progress"]) == 2
    assert list(sandbox.iterdir()) == []


def test_ssp_scenario_owns_its_folder_and_copies_share_it(ssp, sandbox):
    with load_ssp(ssp) as sc:
        folder = Path(sc.units[next(iter(sc.units))].fmu).parent
        assert folder.exists() and sandbox in folder.parents
        twin = copy.deepcopy(sc)
        del twin  # a copy going away does not remove the original's FMUs
        assert folder.exists()
        remote = pickle.loads(pickle.dumps(sc.temporary))
        remote.cleanup()  # a copy in another process (here: unpickled) never removes it
        assert folder.exists()
    assert not folder.exists() and list(sandbox.iterdir()) == []


def test_many_small_entries_are_a_zip_bomb(build_fmu, tmp_path, sandbox):
    src = build_fmu("SlipRing")
    bomb = tmp_path / "bomb.fmu"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info, zin.read(info))
        for i in range(96):  # 96 MiB of zeros in entries of 1 MiB (each under the per-entry ratio check) beside
            # the 0.22 MB of the real FMU: 300 times as a whole
            zout.writestr(f"resources/pad{i:04d}.bin", b"\0" * (1 << 20))
    with pytest.raises(InputError, match="expands .* times"):
        fmu_archive.safe_extract(bomb)
    assert list(sandbox.iterdir()) == []


@pytest.mark.parametrize("attr, value, phrase", [
    ("coupling_theta", "5", "coupling_theta must be in [0, 1]"),
    ("tolerance", "-1", "tolerance must be positive"),
    ("step", "3e-5", "not a whole number of steps"),
    ("step", "1e-300", "steps from start to stop"),
])
def test_ssp_experiment_is_checked_like_toml(ssp, tmp_path, attr, value, phrase):
    import re

    def edit(text: str) -> str:
        out, n = re.subn(rf'{attr}="[^"]*"', f'{attr}="{value}"', text, count=1)
        assert n == 1, f"no {attr} in the master annotation"
        return out

    bad = _rewrite(ssp, tmp_path / "bad.ssp", "SystemStructure.ssd", edit)
    with pytest.raises(InputError, match=re.escape(phrase)):
        load_ssp(bad)


def test_a_step_that_does_not_divide_the_run_is_refused(all_fmus, capsys, tmp_path):
    with pytest.raises(InputError, match=r"use stop = 0\.1 or 0\.1001 s"):
        load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": 0.10005})
    # what callers that derive a stop from a record's length use: the steps the engine runs
    assert on_step_grid(0.0, 0.10005, 1e-4) in (0.1, 0.1001)
    assert on_step_grid(0.0, 33.00005, 1e-4) == pytest.approx(33.0, abs=1.5e-4)
    toml = ROOT / "scenarios" / "breadboard.toml"
    assert main(["run", str(toml), "-o", str(tmp_path / "o"), "--stop", "0.10005", "--fmu-dir", str(all_fmus)]) == 2
    assert "not a whole number of steps" in capsys.readouterr().err


@pytest.mark.parametrize("where", ["scenario", "parameter_set", "requirement", "fifo"])
def test_unbounded_inputs_are_refused_without_reading_them(tmp_path, where):
    """/dev/zero reports 0 bytes and reads without end; a FIFO blocks an open() until a writer comes."""
    import os

    from cosim.analysis.requirements import load_requirement
    from cosim.model.scenario import load_scenario

    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    target = str(fifo) if where == "fifo" else "/dev/zero"
    with pytest.raises(InputError, match="not a regular file"):
        if where in ("scenario", "fifo"):
            load_scenario(Path(target))
        elif where == "requirement":
            load_requirement(target)
        else:
            sc = tmp_path / "s.toml"
            sc.write_text(f'[units.a]\nfmu = "{ROOT}/build/fmus/Sade.fmu"\nparameter_set = "{target}"\n')
            load_scenario(sc)


def test_json_outputs_have_no_infinity_tokens(tmp_path, capsys):
    import json

    import numpy as np

    from cosim.analysis import json_out

    text = json_out.dumps({"a": float("inf"), "b": [np.float64("nan"), 1.5], "c": np.int64(3), "d": (np.inf,)})
    assert text == '{"a": null, "b": [null, 1.5], "c": 3, "d": [null]}'
    json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} token"))
    # a record whose power overflows is refused with the value and its line, before any analysis
    rec = tmp_path / "big.csv"
    rec.write_text("time,Tz\n" + "".join(f"{k / 2000:.6f},{(1e300 if k == 7 else 1e-3):.6e}\n" for k in range(64)))
    assert main(["analyze", str(rec), "-o", str(tmp_path / "a"), "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "big.csv:9: Tz is 1e+300" in err and not (tmp_path / "a").exists()


def test_an_fmu_used_by_two_units_is_extracted_once_per_run(all_fmus, sandbox):
    """Two units of one FMU file share one checked extraction, removed with the last of them; each
    instance keeps its own parameters and state (FMI: instances of one FMU are independent)."""
    import numpy as np

    from cosim.engine.master import Master
    from cosim.model.scenario import load_scenario
    from cosim.model.system import System

    ring = all_fmus / "SlipRing.fmu"
    p = sandbox.parent / "two.toml"
    p.write_text(f"""
[experiment]
stop = 0.02
step = 1.0e-4
[record]
variables = ["a.friction_torque", "b.friction_torque"]
[units.a]
fmu = "{ring}"
[units.a.parameters]
noise_rms = 0.01
[units.b]
fmu = "{ring}"
[units.b.parameters]
noise_rms = 0.0
""")
    system = System(load_scenario(p))
    master = Master(system, progress=False)
    master.start()
    folders = {system.units[n]._dir for n in ("a", "b")}
    assert len(folders) == 1 and list(sandbox.iterdir()) == [next(iter(folders))]
    res = master.run()
    assert res.completed
    assert list(sandbox.iterdir()) == []  # removed with the last unit
    a, b = res.column("a.friction_torque"), res.column("b.friction_torque")
    assert np.std(a[1:]) > 1e-3 and np.all(b == 0.0)  # brush noise in a only: two instances, not one


def test_results_that_cannot_fit_in_memory_are_refused_before_the_run(all_fmus, tmp_path, capsys):
    """9e9 steps passed the step-count check and died with MemoryError (67 GiB) after the units had
    started; now the recorded rows x columns are estimated first."""
    toml = ROOT / "scenarios" / "breadboard.toml"
    out = tmp_path / "o"
    assert main(["run", str(toml), "-o", str(out), "--stop", "900000", "--fmu-dir", str(all_fmus),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "the recorded results would take" in err and "GiB" in err and "record.decimation" in err
    assert not out.exists() and list(sandbox_free(tmp_path)) == []


def sandbox_free(tmp_path: Path):
    return [p for p in tmp_path.iterdir() if p.name.startswith("o.")]
