"""Figures of `cosim run` and of the correlation (cosim.analysis.plots, cosim.analysis.drive_orders,
cosim.correlation.outputs): drive orders on the lines, labels that never overlap, mathtext order
names, a line per figure and the total wall time."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import load_with_fmus

from cosim.analysis.drive_orders import DriveFrequencies, order_mathtext, order_namer, scenario_drive
from cosim.analysis.plots import pyplot


def _label_boxes(fig):
    """The line labels (annotations) of a figure and their text boxes in display space."""
    from matplotlib.text import Annotation

    from cosim.analysis.plots import _text_box

    renderer = fig.canvas.get_renderer()
    anns = [a for ax in fig.axes for a in ax.texts if isinstance(a, Annotation)]
    return anns, [_text_box(a, renderer) for a in anns]


def _no_overlap(boxes) -> bool:
    return not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])


def test_order_names_as_mathtext():
    bb = DriveFrequencies(step_rate=50.0, microsteps=16)  # breadboard: f_e 12.5 Hz, f_s 50 Hz, f_mu 800 Hz
    name = order_namer(bb, 0.5)
    assert [name(f) for f in (12.5, 25.0, 50.0, 100.0, 800.0, 31.0)] == [
        "$f_e$", "$2f_e$", "$f_s$", "$2f_s$", r"$f_\mu$", None]
    assert order_mathtext("3 f_e + 1 f_wg") == "$3f_e + f_{wg}$" and order_mathtext("fixed") == "fixed"
    # the correlation's names are unchanged: electrical orders first, as before
    assert bb.order_of(50.0, 0.5) == "4 f_e"
    # flight: f_e = 0.093 Hz is below two bins of a 3 s window (0.33 Hz): no order is claimed for the
    # 1 Hz torsion mode, the micro-step line 23.7 Hz and its harmonics are named
    flight = DriveFrequencies(step_rate=0.37037, microsteps=64)
    name = order_namer(flight, 1.0 / 3.0)
    assert name(1.0) is None and name(23.667) == r"$f_\mu$" and name(47.33) == r"$2f_\mu$"
    assert flight.order_of(1.0, 1.0 / 3.0) == "11 f_e"  # what the plain rule would have said


def test_scenario_drive_reads_the_sade(all_fmus):
    d = scenario_drive(load_with_fmus("septa24_flight_microstep.toml", all_fmus))
    assert d.f_mu == pytest.approx(0.37037 * 64) and d.rotor_teeth == 50 and d.ratio == 160
    d = scenario_drive(load_with_fmus("breadboard.toml", all_fmus, {"sade.mode": "fullstep_current"}))
    assert d.microsteps == 1 and d.f_s == 50.0


def _breadboard_result():
    """A spectrum like the breadboard's (1 Hz bins): lines at 50 ... 400 Hz, 250 and 300 Hz close."""
    f = np.arange(0.0, 1000.0, 1.0)
    a = np.full(len(f), 1e-8)
    lines = []
    for fr, amp in ((50, 0.099), (100, 1e-2), (150, 2.5e-3), (200, 6e-4), (250, 2e-4), (300, 1e-4),
                    (400, 1.2e-3), (27, 6e-4)):
        a[int(fr)] = amp
        lines.append({"freq_hz": float(fr), "amplitude": amp, "prominence_db": 40.0})
    lines.sort(key=lambda d: -d["amplitude"])
    return {"_spectra": (f, a, f, a ** 2), "lines": lines, "frequency_resolution_hz": 1.0}


def test_spectrum_labels_name_orders_and_do_not_overlap():
    """Before, 250 and 300 Hz printed over each other (labels stacked by a distance rule in data space)."""
    from cosim.analysis.plots import spectrum_figure

    plt = pyplot()
    res = _breadboard_result()
    fig = spectrum_figure(plt, "Tz", res, None, "bb", 500.0, None, order_namer(DriveFrequencies(50.0, 16), 1.0))
    anns, boxes = _label_boxes(fig)
    texts = [a.get_text() for a in anns]
    assert "50 Hz $f_s$" in texts and "250 Hz $5f_s$" in texts and "27 Hz" in texts  # 27 Hz: no order within a bin
    assert _no_overlap(boxes)
    area = fig.axes[0].get_window_extent(fig.canvas.get_renderer())
    assert all(b.x0 >= area.x0 and b.x1 <= area.x1 and b.y1 <= area.y1 for b in boxes)
    plt.close(fig)


def test_residual_figure_prints_orders_in_mathtext_without_collisions():
    from cosim.correlation.outputs import residual_figure

    plt = pyplot()
    f = np.linspace(0.1, 500.0, 5000)
    rng = np.random.default_rng(1)
    resid = 1e-5 * (1 + rng.random(len(f)))
    lines = []
    for fr, order in ((12.5, "1 f_e"), (12.6, "1 f_e + 1 f_wg"), (25.0, "2 f_e"), (37.5, "3 f_e"), (50.0, "4 f_e"),
                      (52.0, None), (62.5, "5 f_e"), (75.0, "6 f_e"), (100.0, "8 f_e"), (112.5, "9 f_e"),
                      (150.0, "12 f_e"), (250.0, "20 f_e"), (262.5, "21 f_e"), (300.0, "24 f_e")):
        amp = 10 ** rng.uniform(-4, -3)
        resid[np.argmin(abs(f - fr))] = amp
        lines.append({"freq_hz": fr, "amplitude": amp, "order": order})
    fig = residual_figure(plt, f, resid, np.full(len(f), 5e-5), lines, "Tz", "N.m")
    anns, boxes = _label_boxes(fig)
    texts = [a.get_text() for a in anns]
    assert len(anns) == len(lines) - 1  # 12.5 and 12.6 Hz share a label
    assert "12.5/12.6 Hz $f_e$/$f_e + f_{wg}$" in texts and "52 Hz" in texts and "50 Hz $f_s$" in texts
    assert not any("f_" in re.sub(r"\$[^$]*\$", "", t) for t in texts)  # no order name outside mathtext
    assert _no_overlap(boxes)
    plt.close(fig)


def test_run_reports_each_figure_and_the_total_time(tmp_path, all_fmus, capsys):
    from cosim.cli import main
    from cosim.pipeline import run_to_folder

    sc = load_with_fmus("motor_fixed_load_microstep.toml", all_fmus, {"experiment.stop": 0.2})
    seen = []
    done = run_to_folder(sc, tmp_path / "r", progress=False, on_figure=seen.append)
    pngs = sorted(p.name for p in done.folder.glob("*.png"))
    channels = [c for c in done.report["analysis"] if c != "meta"]
    assert sorted(p.name for p in seen) == pngs and len(pngs) == 3 * len(channels)
    rc = main(["run", str(sc.path), "-o", str(tmp_path / "cli"), "--fmu-dir", str(all_fmus), "--stop", "0.2",
               "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0
    total = next(ln for ln in out.splitlines() if ln.strip().startswith("total"))
    wall = float(total.split()[1])
    sim = float(total.split("simulation")[1].split()[0])
    assert wall >= sim > 0
