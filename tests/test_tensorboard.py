"""--tensorboard DIR (the `tensorboard` extra): the scalars written equal metrics.jsonl's (train) and curves.jsonl's
per member (sweep), at their vector steps; a missing extra is one line and exit 2. Skipped without tensorboardX.
Each test names the one-line mistake it is there to catch."""
import struct
import sys

import pytest

pytest.importorskip("tensorboardX")
from tensorboardX.proto.event_pb2 import Event  # noqa: E402

from auvjax import files, sweep, tensorboard, train  # noqa: E402


def _scalars(folder) -> dict:
    """{tag: [(step, value), ...]} of the event files in `folder` (TFRecord framing: length, crc, data, crc)."""
    out: dict = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (n,) = struct.unpack("<Q", data[at:at + 8])
            event = Event.FromString(data[at + 12:at + 12 + n])
            at += 12 + n + 4
            for value in event.summary.value:
                out.setdefault(value.tag, []).append((event.step, value.simple_value))
    return out


def test_boards_write_every_number_at_its_step_and_the_update_rate_from_the_second_chunk(tmp_path):
    # catches the step axis taken from the chunk index, a row's position fields plotted as scalars, and the update
    # rate divided by the run's whole wall time instead of the chunk's
    boards = tensorboard.Boards(tmp_path)
    rows = [{"chunk": 0, "vector_steps": 50, "wall_s": 10.0, "reward": -1.5, "updates": 100.0},
            {"chunk": 1, "vector_steps": 100, "wall_s": 12.0, "reward": -0.5, "updates": 100.0}]
    for row in rows:
        boards.write(row, "member-0001")
    boards.close()
    got = _scalars(tmp_path / "member-0001")
    assert set(got) == {"train/reward", "train/updates", "train/updates_per_s"}
    assert got["train/reward"] == [(50, -1.5), (100, -0.5)] and got["train/updates_per_s"] == [(100, 50.0)]
    tensorboard.Boards(None).write(rows[0])  # no folder: nothing written, nothing raised


@pytest.mark.slow
def test_train_writes_metrics_jsonl_scalars_to_tensorboard(tmp_path, capsys):
    # catches --tensorboard parsed but not passed to the run, and a chunk written before its metrics are final
    board = tmp_path / "tb"
    assert train.main(["--preset", "tiny", "--out", str(tmp_path / "run"), "--tensorboard", str(board),
                       "--no-progress"]) == 0
    rows = files.read_jsonl(tmp_path / "run" / train.METRICS)
    got = _scalars(board)
    for key in ("reward", "mse_x", "mse_y", "mse_psi", "critic_loss", "q_mean", "diverged", "skipped_updates"):
        steps, values = zip(*got[f"train/{key}"])
        assert list(steps) == [r["vector_steps"] for r in rows], key
        assert list(values) == pytest.approx([r[key] for r in rows], rel=1e-6), key  # float32 in the event file
    assert len(got["train/updates_per_s"]) == len(rows) - 1


@pytest.mark.slow
def test_sweep_writes_one_run_per_member(tmp_path, capsys):
    # catches every member written into one run (their curves interleaved) and a member's row given another's
    board = tmp_path / "tb"
    assert sweep.main(["--preset", "tiny", "--no-progress", "--no-plot", "--devices", "1", "--grid",
                       "actor_lr=1e-3,1e-4", "--out", str(tmp_path / "sweep"), "--tensorboard", str(board)]) == 0
    rows = files.read_jsonl(tmp_path / "sweep" / "curves.jsonl")
    assert sorted(p.name for p in board.iterdir()) == ["member-0000", "member-0001"]
    for member in (0, 1):
        mine = [r for r in rows if r["member"] == member]
        steps, values = zip(*_scalars(board / f"member-{member:04d}")["train/critic_loss"])
        assert list(steps) == [r["vector_steps"] for r in mine]
        assert list(values) == pytest.approx([r["critic_loss"] for r in mine], rel=1e-6)


def test_a_missing_extra_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    # catches the import failing later, inside the training loop (a traceback after the compile), or not named
    monkeypatch.setitem(sys.modules, "tensorboardX", None)
    with pytest.raises(SystemExit) as exc:
        train.parse(["--preset", "tiny", "--out", str(tmp_path / "run"), "--tensorboard", str(tmp_path / "tb")])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and "--tensorboard" in err and "tensorboard" in err
