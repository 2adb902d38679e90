"""Kill-and-resume trial: stop `python -m auvjax.train` by SIGKILL, SIGTERM or SIGINT at random moments, with and
without --no-save-buffer, continue it, and compare it with an uninterrupted run.

    python experiments/kill_resume.py [--trials 10] [--seed 0] [--out experiments/results]

Two uninterrupted runs of a small config (the `tiny` preset with 400 episodes in 20 chunks) are the references:
one with the default flags (the replay buffer is checkpointed; a second such run must equal it) and one with
--no-save-buffer. Each trial (every other one with --no-save-buffer) starts the same run in its own folder and
stops it twice, each time with a signal drawn uniformly from SIGKILL, SIGTERM and SIGINT, at a random moment: once
the process holds the folder's lock and the log holds k lines (k drawn uniformly from those logged so far up to
19), after a further delay drawn uniformly from [0, 1.5 x the mean chunk time], so stops land before the first
checkpoint, inside chunks, between a log line and its checkpoint, during checkpoint writes and during the final
evaluation; one first stop in three comes instead 1-5 s after the start (imports, compilation: before anything
is saved, or before the first chunk). After each stop the run is continued the way its last line says:
`--resume DIR` when the folder holds the run's config (a checkpoint, or a run stopped before its first one), else
the same command again (never --overwrite). The second stop hits that continuation; a last one runs to the end.

A SIGTERM or SIGINT stop is clean when the process exits 143 / 130 with no traceback and its last line names
`--resume DIR` (or, stopped before any work, says only that it was stopped); after every stop the folder's checkpoint, if any, passes the
resume check (`checkpoint.check_run`). A trial with the buffer passes when its stops were clean and its final
checkpoint is byte-identical to the reference's, its metrics.jsonl has each chunk once with the reference's numbers
(wall times aside) and its eval.json equals the reference's bar the training time. A trial without the buffer
passes when its stops were clean, it completed (eval.json, each chunk logged once), and the continuation that
restarted from a checkpoint inside the run warned that it is not identical; no temporary file is left in either.
Writes kill_resume.json and kill_resume.md to --out.
"""
from __future__ import annotations

import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from auvjax import checkpoint, cli, files, report, train  # noqa: E402
from auvjax.provenance import cpu_model  # noqa: E402

FLAGS = ["--preset", "tiny", "--episodes", "400", "--num-chunks", "20", "--no-progress"]
CHUNKS = 20
CHUNK_STEPS = 400 * 10 // CHUNKS  # 400 episodes of 10 steps (tiny: 1 s at dt 0.1) in 20 chunks
SIGNALS = (signal.SIGKILL, signal.SIGTERM, signal.SIGINT)
WARNING = "NOT identical to an uninterrupted run"
EARLY_S = (1.0, 5.0)  # a stop during start-up or compilation: this long after the start (the package is imported)


def parse(argv):
    """Flags: trials, seed of the stop times and signals, output folder."""
    p = cli.ArgumentParser(prog="python experiments/kill_resume.py", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=cli.bounded(int, 1, 1000), default=10, help="trials, two stops each (1 to "
                   "1000) [10]")
    p.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1), default=0, help="seed of the stops [0]")
    p.add_argument("--out", default="experiments/results", help="output folder [experiments/results]")
    args = p.parse_args(argv)
    try:
        files.ensure_dir(args.out)
    except files.OutputError as err:
        cli.fail(p.prog, f"argument --out: {err}")
    return args


def _start(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "auvjax.train", *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _finish(*args) -> str:
    """Run train to its end; its stderr."""
    proc = _start(*args)
    _, err = proc.communicate(timeout=900)
    if proc.returncode != 0:
        raise RuntimeError(f"train {' '.join(args)} failed: {err.strip().splitlines()[-1:]}")
    return err


def _continue(out: Path, fresh: list[str]) -> list[str]:
    """How a stopped run goes on: --resume when its folder holds its config, else the same command again."""
    return ["--resume", str(out), "--no-progress"] if (out / checkpoint.CONFIG).exists() else fresh


def _stop_in_training(lines: int | None, delay: float, signum: int, out: Path, *args) -> dict:
    """Start a run, wait until it holds the folder's lock and its log holds `lines` lines (None: not at all, a stop
    during start-up and compilation), then `delay` s more, then send `signum` (if still running)."""
    proc = _start(*args)
    log, lock = out / train.METRICS, out / files.LOCK
    started = lambda: lock.exists() and lock.read_text().strip() == str(proc.pid)  # this process holds the folder
    while lines is not None and proc.poll() is None and not (started() and len(files.read_jsonl(log)) >= lines):
        time.sleep(0.005)
    try:
        proc.wait(timeout=delay)
        finished = True
    except subprocess.TimeoutExpired:
        proc.send_signal(signum)
        finished = False
    _, err = proc.communicate(timeout=300)
    last = (err.strip().splitlines() or [""])[-1]
    name = signal.Signals(signum).name
    if finished or signum == signal.SIGKILL:
        clean = None  # nothing to say: a finished run, or a process given no chance to speak
    else:
        said = last.endswith(f"stopped by {name}") and not (out / checkpoint.CONFIG).exists()  # before any work
        clean = (proc.returncode == 128 + signum and "Traceback" not in err and f"stopped by {name}" in last
                 and (f"--resume {out}" in last or "nothing was saved" in last or said))
    return {"signal": name, "after_lines": lines, "delay_s": delay, "finished_first": finished,
            "exit_code": proc.returncode, "clean": clean, "last_line": last}


def _state(out: Path) -> dict:
    chunks = [r["chunk"] for r in files.read_jsonl(out / train.METRICS)] if (out / train.METRICS).exists() else []
    ckpt = out / checkpoint.CHECKPOINT
    steps = int(checkpoint.read_state_dict(ckpt)["step"]) if ckpt.exists() else 0
    try:
        valid = checkpoint.check_run(out).raw is not None if ckpt.exists() else None
    except files.FileFormatError:
        valid = False
    return {"chunks_logged": len(chunks), "checkpoint": ckpt.exists(), "chunks_checkpointed": steps // CHUNK_STEPS,
            "checkpoint_valid": valid, "config_saved": (out / checkpoint.CONFIG).exists()}


def _same(out: Path, ref: Path) -> dict:
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]
    ev = lambda d: {k: v for k, v in files.read_json(d / train.EVAL).items() if k != "train_seconds"}
    return {"checkpoint_identical": (out / checkpoint.CHECKPOINT).read_bytes()
            == (ref / checkpoint.CHECKPOINT).read_bytes(),
            "log_identical": strip(files.read_jsonl(out / train.METRICS)) == strip(files.read_jsonl(ref / train.METRICS)),
            "eval_identical": ev(out) == ev(ref)}


def trial(i: int, rng: np.random.Generator, refs: dict, chunk_s: float, work: Path) -> dict:
    """One trial: two stops by random signals at random moments, continued each time, run to the end, compared."""
    save_buffer = i % 2 == 0
    out = work / f"trial{i}"
    fresh = [*FLAGS, "--out", str(out), *([] if save_buffer else ["--no-save-buffer"])]
    stops = []
    for k in range(2):
        how = fresh if k == 0 else _continue(out, fresh)
        done = len(files.read_jsonl(out / train.METRICS)) if (out / train.METRICS).exists() else 0
        early = k == 0 and rng.random() < 1 / 3
        lines = None if early else int(rng.integers(min(done, CHUNKS - 1), CHUNKS))
        delay = float(rng.uniform(*EARLY_S) if early else rng.uniform(0, 1.5 * chunk_s))
        signum = SIGNALS[int(rng.integers(len(SIGNALS)))]
        stop = _stop_in_training(lines, delay, signum, out, *how)
        stops.append({**stop, **_state(out), "started_by": "resume" if how[0] == "--resume" else "start"})
    how = _continue(out, fresh)
    mid_run = (out / checkpoint.CHECKPOINT).exists() and 0 < _state(out)["chunks_checkpointed"] < CHUNKS
    err = _finish(*how)
    chunks = [r["chunk"] for r in files.read_jsonl(out / train.METRICS)]
    result = {"trial": i, "save_buffer": save_buffer, "stops": stops,
              "completed_by": "resume" if how[0] == "--resume" else "start (nothing saved yet)",
              "completed": (out / train.EVAL).exists() and chunks == list(range(CHUNKS)),
              "warned": WARNING in err, "warning_due": not save_buffer and mid_run,
              "stale_tmp": sorted(p.name for p in out.glob(".*.tmp")),
              **_same(out, refs["buffer" if save_buffer else "no_buffer"])}
    clean = all(s["clean"] is not False and s["checkpoint_valid"] is not False for s in stops)
    if save_buffer:
        exact = result["checkpoint_identical"] and result["log_identical"] and result["eval_identical"]
        result["passed"] = clean and exact and result["completed"] and not result["stale_tmp"]
    else:
        result["passed"] = (clean and result["completed"] and result["warned"] == result["warning_due"]
                            and not result["stale_tmp"])
    shutil.rmtree(out)
    return result


def _phase(stop: dict) -> str:
    if stop["finished_first"]:
        return "after the run had finished"
    if stop["after_lines"] is None and not stop["config_saved"]:
        return "during start-up (nothing saved)"
    if not stop["checkpoint"]:
        return "before the first checkpoint"
    if stop["chunks_logged"] > stop["chunks_checkpointed"]:
        return "between a log line and its checkpoint (or during its write)"
    return "after the last chunk (during evaluation)" if stop["chunks_logged"] >= CHUNKS else "inside a chunk"


def markdown(res: dict) -> str:
    """The trial as text and a table."""
    by = lambda key: ", ".join(f"{v} {k}" for k, v in res[key].items())
    lines = report.header(
        "Kill-and-resume trial", f"python experiments/kill_resume.py --trials {res['trials']} --seed {res['seed']}",
        f"Machine: {res['cpu']}; an uninterrupted run takes {res['reference_wall_s']:.1f} s, a chunk "
        f"{res['chunk_s']:.2f} s (`python -m auvjax.train {' '.join(FLAGS)}`); the whole trial "
        f"{res['trial_wall_s']:.0f} s.", prov=res.get(report.KEY))
    lines += report.paragraph(
        f"**{res['stops']} stops in {res['trials']} trials ({by('signals')}); {res['passed']} of "
        f"{res['trials']} trials pass.** With the replay buffer {res['passed_buffer']} of {res['trials_buffer']} "
        "continued runs are identical to the uninterrupted one (final checkpoint byte for byte, every log "
        f"line, eval.json); without it (--no-save-buffer) {res['passed_no_buffer']} of "
        f"{res['trials_no_buffer']} complete, each chunk logged once, with the warning where the restart came "
        f"from a checkpoint inside the run. SIGTERM and SIGINT stops: {res['clean']} of {res['spoken']} "
        "clean (exit 143 / 130, no traceback, a last line naming `--resume DIR`); every checkpoint left by a "
        f"stop passes the resume check: {res['checkpoints_valid']} of {res['checkpoints_left']}. Stops landed: "
        f"{by('phases')}.")
    lines += report.table(
        ["trial", "buffer", "stops: signal after log line + delay [s] -> exit code", "chunks logged",
         "stopped runs started by", "completed by", "warned", "passed"],
        ([t["trial"], "yes" if t["save_buffer"] else "no",
          "; ".join(f"{s['signal']} {'start' if s['after_lines'] is None else s['after_lines']} + {s['delay_s']:.2f} "
                    f"-> {s['exit_code']}" for s in t["stops"]),
          ", ".join(str(s["chunks_logged"]) for s in t["stops"]), ", ".join(s["started_by"] for s in t["stops"]),
          t["completed_by"], "yes" if t["warned"] else "no", "yes" if t["passed"] else "NO"]
         for t in res["per_trial"]))
    return report.document(lines)


def _count(items) -> dict:
    out: dict[str, int] = {}
    for k in items:
        out[k] = out.get(k, 0) + 1
    return out


def main(argv=None) -> int:
    """Run the trial and write the results."""
    args = parse(sys.argv[1:] if argv is None else argv)
    rng = np.random.default_rng(args.seed)
    work = Path(tempfile.mkdtemp(prefix="auvjax-kill-"))
    start = time.perf_counter()
    refs = {"buffer": work / "reference", "no_buffer": work / "reference-no-buffer"}
    _finish(*FLAGS, "--out", str(refs["buffer"]))  # compiles (or loads the compile cache)
    t0 = time.perf_counter()
    _finish(*FLAGS, "--out", str(work / "warm"))
    wall = time.perf_counter() - t0
    _finish(*FLAGS, "--out", str(refs["no_buffer"]), "--no-save-buffer")
    times = [r["wall_s"] for r in files.read_jsonl(refs["buffer"] / train.METRICS)]
    chunk_s = (times[-1] - times[0]) / (len(times) - 1)
    if not all(_same(work / "warm", refs["buffer"]).values()):
        raise SystemExit("two uninterrupted runs differ: the trainer is not deterministic")
    per_trial = []
    for i in range(args.trials):
        per_trial.append(trial(i, rng, refs, chunk_s, work))
        t = per_trial[-1]
        print(f"trial {i} ({'buffer' if t['save_buffer'] else 'no buffer'}): {'passed' if t['passed'] else 'FAILED'} "
              f"({[(s['signal'], s['chunks_logged'], s['exit_code']) for s in t['stops']]})", file=sys.stderr)
    stops = [s for t in per_trial for s in t["stops"]]
    spoken = [s for s in stops if s["clean"] is not None]
    left = [s for s in stops if s["checkpoint_valid"] is not None]
    res = {"trials": args.trials, "seed": args.seed, "stops": len(stops),
           "signals": _count(s["signal"] for s in stops), "phases": _count(_phase(s) for s in stops),
           "passed": sum(t["passed"] for t in per_trial),
           "trials_buffer": sum(t["save_buffer"] for t in per_trial),
           "passed_buffer": sum(t["passed"] for t in per_trial if t["save_buffer"]),
           "trials_no_buffer": sum(not t["save_buffer"] for t in per_trial),
           "passed_no_buffer": sum(t["passed"] for t in per_trial if not t["save_buffer"]),
           "spoken": len(spoken), "clean": sum(bool(s["clean"]) for s in spoken),
           "checkpoints_left": len(left), "checkpoints_valid": sum(bool(s["checkpoint_valid"]) for s in left),
           "reference_wall_s": wall, "chunk_s": chunk_s,
           "cpu": f"{cpu_model() or platform.machine()}, {os.cpu_count()} cores", "per_trial": per_trial}
    res["trial_wall_s"] = time.perf_counter() - start
    out = Path(args.out)
    report.write(out / "kill_resume.json", res, markdown, compact=True)
    shutil.rmtree(work)
    print(markdown(res))
    return 0 if res["passed"] == res["trials"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
