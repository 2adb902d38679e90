"""Kill-and-resume trial: SIGKILL `python -m auvjax.train` at random moments, resume, compare with an unbroken run.

    python experiments/kill_resume.py [--trials 24] [--seed 0] [--out experiments/results]

One uninterrupted run of a small config (the `tiny` preset with 400 episodes in 20 chunks, default flags: the
replay buffer is checkpointed) is the reference; a second one must equal it. Each trial starts the same run in
its own folder and kills it with SIGKILL at a random moment of its training: once the log holds k lines (k drawn
uniformly from 0-19), after a further delay drawn uniformly from [0, 1.5 x the mean chunk time], so kills land
inside chunks, between a log line and its checkpoint, and during checkpoint writes. With probability 1/2 the
resumed run is killed again the same way. Then the run is continued with `--resume` (or, when the kill came
before the first checkpoint, started again with `--overwrite`) until it finishes. A trial passes when its final
checkpoint is byte-identical to the reference's, its metrics.jsonl has each chunk once with the reference's
numbers (wall times aside), and its eval.json equals the reference's bar the training time.
Writes kill_resume.json and kill_resume.md to --out.
"""
from __future__ import annotations

import os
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
CHUNK_STEPS = 400 * 10 // 20  # 400 episodes of 10 steps (tiny: 1 s at dt 0.1) in 20 chunks


def parse(argv):
    """Flags: trials, seed of the kill times, output folder."""
    p = cli.ArgumentParser(prog="python experiments/kill_resume.py", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=cli.bounded(int, 1, 1000), default=24, help="trials (1 to 1000) [24]")
    p.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1), default=0, help="seed of the kill times [0]")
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


def _finish(*args) -> None:
    proc = _start(*args)
    _, err = proc.communicate(timeout=900)
    if proc.returncode != 0:
        raise RuntimeError(f"train {' '.join(args)} failed: {err.strip().splitlines()[-1:]}")


def _kill_in_training(lines: int, delay: float, out: Path, *args) -> dict:
    """Start a run, wait until its log holds `lines` lines, then `delay` s more, then SIGKILL it (if still running)."""
    proc = _start(*args)
    log = out / train.METRICS
    while proc.poll() is None and len(files.read_jsonl(log) if log.exists() else []) < lines:
        time.sleep(0.005)
    try:
        proc.wait(timeout=delay)
        return {"after_lines": lines, "delay_s": delay, "finished_first": True}
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    return {"after_lines": lines, "delay_s": delay, "finished_first": False}


def _state(out: Path) -> dict:
    chunks = [r["chunk"] for r in files.read_jsonl(out / train.METRICS)] if (out / train.METRICS).exists() else []
    ckpt = out / checkpoint.CHECKPOINT
    steps = int(checkpoint.read_state_dict(ckpt)["step"]) if ckpt.exists() else 0
    return {"chunks_logged": len(chunks), "checkpoint": ckpt.exists(), "chunks_checkpointed": steps // CHUNK_STEPS}


def _same(out: Path, ref: Path) -> dict:
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]
    ev = lambda d: {k: v for k, v in files.read_json(d / train.EVAL).items() if k != "train_seconds"}
    return {"checkpoint_identical": (out / checkpoint.CHECKPOINT).read_bytes()
            == (ref / checkpoint.CHECKPOINT).read_bytes(),
            "log_identical": strip(files.read_jsonl(out / train.METRICS)) == strip(files.read_jsonl(ref / train.METRICS)),
            "eval_identical": ev(out) == ev(ref)}


def trial(i: int, rng: np.random.Generator, ref: Path, chunk_s: float, work: Path) -> dict:
    """One trial: kill (once or twice), resume to the end, compare."""
    out = work / f"trial{i}"
    kills = []
    args = [*FLAGS, "--out", str(out)]
    for k in range(1 + int(rng.random() < 0.5)):
        resume = k > 0 and (out / checkpoint.CHECKPOINT).exists()
        how = ["--resume", str(out), "--no-progress"] if resume else [*args, "--overwrite"]
        done = len(files.read_jsonl(out / train.METRICS)) if resume else 0
        lines = int(rng.integers(done, 20)) if done < 20 else 20
        kill = _kill_in_training(lines, float(rng.uniform(0, 1.5 * chunk_s)), out, *how)
        kills.append({**kill, **_state(out), "resumed": resume})
    if (out / checkpoint.CHECKPOINT).exists():
        _finish("--resume", str(out), "--no-progress")
        how = "resume"
    else:
        _finish(*args, "--overwrite")
        how = "restart (killed before the first checkpoint)"
    result = {"trial": i, "kills": kills, "completed_by": how, **_same(out, ref)}
    result["passed"] = result["checkpoint_identical"] and result["log_identical"] and result["eval_identical"]
    shutil.rmtree(out)
    return result


def markdown(res: dict) -> str:
    """The trial as a table."""
    lines = report.header(
        "Kill-and-resume trial", f"python experiments/kill_resume.py --trials {res['trials']}",
        f"An uninterrupted run takes {res['reference_wall_s']:.1f} s, a chunk {res['chunk_s']:.2f} s "
        f"(`python -m auvjax.train {' '.join(FLAGS)}`).", prov=res.get(report.KEY))
    lines += report.paragraph(
        f"**{res['kills']} kills (SIGKILL) in {res['trials']} trials; {res['passed']} of {res['trials']} resumed runs "
        "are identical to the uninterrupted one** (final checkpoint byte for byte, every log line, eval.json). Kills "
        "landed: " + ", ".join(f"{v} {k}" for k, v in res["phases"].items()) + ".")
    lines += report.table(
        ["trial", "killed after log line + delay [s]", "chunks logged at each kill", "completed by", "identical"],
        ([t["trial"], ", ".join(f"{k['after_lines']} + {k['delay_s']:.2f}" for k in t["kills"]),
          ", ".join(str(k["chunks_logged"]) for k in t["kills"]), t["completed_by"], "yes" if t["passed"] else "NO"]
         for t in res["per_trial"]))
    return report.document(lines)


def _phase(kill: dict, total: int) -> str:
    if kill["finished_first"]:
        return "after the run had finished"
    if not kill["checkpoint"]:
        return "before the first checkpoint"
    if kill["chunks_logged"] > kill["chunks_checkpointed"]:
        return "between a log line and its checkpoint (or during its write)"
    return "after the last chunk (during evaluation)" if kill["chunks_logged"] >= total else "inside a chunk"


def main(argv=None) -> int:
    """Run the trial and write the results."""
    args = parse(sys.argv[1:] if argv is None else argv)
    rng = np.random.default_rng(args.seed)
    work = Path(tempfile.mkdtemp(prefix="auvjax-kill-"))
    ref = work / "reference"
    _finish(*FLAGS, "--out", str(ref))  # compiles (or loads the compile cache)
    t0 = time.perf_counter()
    _finish(*FLAGS, "--out", str(work / "warm"))
    wall = time.perf_counter() - t0
    times = [r["wall_s"] for r in files.read_jsonl(ref / train.METRICS)]
    chunk_s = (times[-1] - times[0]) / (len(times) - 1)
    if not all(_same(work / "warm", ref).values()):
        raise SystemExit("two uninterrupted runs differ: the trainer is not deterministic")
    total = len(files.read_jsonl(ref / train.METRICS))
    per_trial = []
    for i in range(args.trials):
        per_trial.append(trial(i, rng, ref, chunk_s, work))
        print(f"trial {i}: {'identical' if per_trial[-1]['passed'] else 'DIFFERS'} "
              f"({[k['chunks_logged'] for k in per_trial[-1]['kills']]} chunks logged at the kills)", file=sys.stderr)
    phases: dict[str, int] = {}
    for t in per_trial:
        for k in t["kills"]:
            phases[_phase(k, total)] = phases.get(_phase(k, total), 0) + 1
    res = {"trials": args.trials, "kills": sum(len(t["kills"]) for t in per_trial),
           "passed": sum(t["passed"] for t in per_trial), "phases": phases, "reference_wall_s": wall,
           "chunk_s": chunk_s,
           "cpu": f"{cpu_model()}, {os.cpu_count()} cores", "per_trial": per_trial}
    out = Path(args.out)
    report.write(out / "kill_resume.json", res, markdown)
    shutil.rmtree(work)
    print(markdown(res))
    return 0 if res["passed"] == res["trials"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
