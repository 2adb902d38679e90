"""python -m auvjax.plot: learning curves from metrics.jsonl, and its one-line errors. Each test names the one-line
mistake it is there to catch."""
import json

import pytest

from auvjax import plot


def _run(folder, scale, chunks=3):
    folder.mkdir()
    rows = [{"chunk": i, "vector_steps": 10 * (i + 1), "wall_s": float(i), **{k: scale * (i + 1) + j for j, (k, _, _)
                                                                           in enumerate(plot.PANELS)}}
            for i in range(chunks)]
    (folder / plot.METRICS).write_text("".join(json.dumps(r) + "\n" for r in rows))
    return rows


def test_each_panel_draws_its_own_metric_for_every_run(tmp_path):
    # catches a panel drawing another metric (the keys shifted by one), a run left out, and steps not on the x axis
    a, b = _run(tmp_path / "a", 1.0), _run(tmp_path / "b", 2.0)
    assert plot.main([str(tmp_path / "a"), str(tmp_path / "b" / plot.METRICS), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig = plot.plot_curves({"a": a, "b": b})
    for ax, (key, _, _) in zip(fig.axes, plot.PANELS):
        assert [list(line.get_ydata()) for line in ax.lines] == [[r[key] for r in a], [r[key] for r in b]]
        assert list(ax.lines[0].get_xdata()) == [10, 20, 30]


@pytest.mark.parametrize("make, says", [
    (lambda d: None, "does not exist"),
    (lambda d: (d.mkdir(), (d / plot.METRICS).write_text("")), "holds no chunk yet"),
    (lambda d: (d.mkdir(), (d / plot.METRICS).write_text('{"vector_steps": 1, "reward": 0.5}\n')), "no number mse_x"),
])
def test_bad_runs_are_one_line_and_exit_2(make, says, tmp_path, capsys):
    # catches a missing or empty log plotted as an empty figure, and a foreign file's traceback
    make(tmp_path / "run")
    with pytest.raises(SystemExit) as exc:
        plot.main([str(tmp_path / "run"), "--out", str(tmp_path / "c.png")])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and "argument RUN" in err and says in err
    assert not (tmp_path / "c.png").exists()


@pytest.mark.parametrize("module", ["auvjax.plot", "auvjax.export", "auvjax.gym_bench"])
def test_help_prints_without_the_extras(module, capsys):
    # catches a CLI whose module imports its optional extra at the top (--help would fail without it) or whose
    # help text carries a bare '%'
    import importlib

    with pytest.raises(SystemExit) as exc:
        importlib.import_module(module).main(["--help"])
    assert exc.value.code == 0 and capsys.readouterr().out.startswith("usage:")
