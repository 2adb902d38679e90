"""auvjax.report's figures: a palette PNG that keeps the plot's colours at a fraction of the bytes, written
atomically. Each test names the one-line mistake it is there to catch."""
import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from auvjax import files, report


def _figure():
    fig = Figure(figsize=(4, 3))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    t = np.linspace(0, 6, 200)
    for c, phase in (("#ff0000", 0.0), ("#0000ff", 1.0), ("#00aa00", 2.0)):
        ax.plot(t, np.sin(t + phase), color=c, lw=4)
    return fig


def test_png_is_a_palette_of_at_most_the_colours_asked_and_keeps_the_lines():
    # catches the quantization dropped (an RGBA PNG at full size) or the colour count ignored
    fig = _figure()
    data = report.png(fig, dpi=80, colors=16)
    raw = io.BytesIO()
    fig.savefig(raw, format="png", dpi=80)
    img = Image.open(io.BytesIO(data))
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and img.mode == "P" and len(img.getcolors()) <= 16
    assert img.size == Image.open(raw).size and len(data) < len(raw.getvalue())
    rgb = np.asarray(img.convert("RGB")).reshape(-1, 3).astype(int)
    for colour in ((255, 0, 0), (0, 0, 255), (0, 170, 0)):  # each line's colour is still there
        assert np.abs(rgb - colour).sum(axis=1).min() <= 24


def test_write_figure_writes_the_png_bytes_and_no_temporary_file(tmp_path):
    # catches a write that leaves its temporary file beside the figure, or writes something else than png()
    fig = _figure()
    report.write_figure(tmp_path / "f.png", fig, dpi=60, colors=32)
    assert [p.name for p in tmp_path.iterdir()] == ["f.png"]
    assert (tmp_path / "f.png").read_bytes() == report.png(fig, dpi=60, colors=32)


def test_compact_write_rounds_measurements_keeps_inputs_and_parses_back(tmp_path):
    # catches decimal places taken for significant digits (1.23456789e-05 kept as 1e-05), a run's inputs rounded
    # with its measurements (the config's pi read back as 3.14159), a setting's measured results kept whole beside
    # its inputs (smoothness' settings), the whitespace kept, or NaN written as NaN
    result = {"mse": [1.23456789e-05, 123456.789, 2.0, float("nan")], "n": 7,
              "config": {"heading_slip_max": float(np.pi)},
              "settings": {"gains": [0.123456789], "validation": {"rate": 0.987654321}, "test": [{"mse": 2 / 3}]}}
    stamped = report.write(tmp_path / "r.json", result, compact=True, prov={"commit": None})
    text = (tmp_path / "r.json").read_text()
    assert " " not in text and text.endswith("}\n")
    back = files.read_json(tmp_path / "r.json")
    assert back["mse"] == [1.23457e-05, 123457.0, 2.0, None] and back["n"] == 7
    assert back["config"]["heading_slip_max"] == float(np.pi) and back["settings"]["gains"] == [0.123456789]
    assert back["settings"]["validation"] == {"rate": 0.987654} and back["settings"]["test"] == [{"mse": 0.666667}]
    assert stamped["mse"][0] == 1.23456789e-05  # the result handed back (and to the Markdown) is not rounded
    report.write(tmp_path / "full.json", result, prov={"commit": None})
    assert files.read_json(tmp_path / "full.json")["mse"][0] == 1.23456789e-05  # only a compact write rounds
