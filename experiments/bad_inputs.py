"""A hostile tester's battery: bad inputs and injected faults for every CLI, each checked against the contract.

    python experiments/bad_inputs.py [--out experiments/results] [--only CLASS]

The contract: a bad input or a broken file ends with exactly one line on stderr that starts with the command's
name and says `error:`, no traceback, and exit code 2; a fault during a run (a disk that fills up) exits 1 with one
error line. Each case runs the real CLI in a subprocess inside a fresh temporary folder; where a case needs a run
folder, one tiny training run made at the start is copied and then damaged. Writes bad_inputs.json and
bad_inputs.md (every case: class, command, exit code, error line, verdict) to --out.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from auvjax import checkpoint, cli, files, report  # noqa: E402
from auvjax.provenance import cpu_model  # noqa: E402

TINY = ["--preset", "tiny", "--no-progress"]
TRAIN, ROLLOUT, BENCH, SWEEP = "auvjax.train", "auvjax.rollout", "auvjax.bench", "auvjax.sweep"
SMALL_ROLLOUT = ["--num-rollouts", "8", "--horizon", "2"]
SMALL_SWEEP = ["--preset", "tiny", "--grid", "actor_lr=1e-3,2e-3", "--no-progress", "--no-plot"]


def _flip(path: Path, at: int) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= 0x40
    path.write_bytes(bytes(data))


def _edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _set(section: str, key: str, value):
    return lambda d: d[section].__setitem__(key, value)


def flag_cases() -> list[tuple]:
    """Unknown flags, wrong types, out-of-range and non-finite numbers, unknown choices, cross-field checks."""
    per_cli = {
        TRAIN: [*TINY, "--out", "o"], ROLLOUT: [*SMALL_ROLLOUT, "--out", "o"], SWEEP: [*SMALL_SWEEP, "--out", "o"],
        f"{BENCH} sim": ["--quick", "--out", "o.json"], f"{BENCH} train": ["--quick", "--out", "o.json"]}
    bad = [["--no-such-flag"], ["--dt", "abc"], ["--dt", "-1"], ["--dt", "nan"], ["--dt", "inf"],
           ["--horizon", "0"], ["--start", "moon"], ["--dtype", "float16"], ["--eps-mass", "2"],
           ["--sin-freq-low", "3", "--sin-freq-high", "1"], ["--disturbance", "gravity"], ["--tau-max", "-5"],
           ["--q-weight", "1,2"]]
    out = []
    for prog, base in per_cli.items():
        for b in bad:
            if prog == ROLLOUT and b[0] == "--q-weight":
                b = ["--controller", "pilot"]
            out.append(("flags", prog, base + b, None, 2))
    out += [("flags", TRAIN, [*TINY, "--num-envs", "0"], None, 2),
            ("flags", TRAIN, [*TINY, "--episodes", "1.5"], None, 2),
            ("flags", TRAIN, [*TINY, "--num-chunks", "7"], None, 2),
            ("flags", TRAIN, [*TINY, "--gamma", "1.5"], None, 2),
            ("flags", TRAIN, [*TINY, "--buffer-size", "2"], None, 2),
            ("flags", TRAIN, [*TINY, "--seed", "-1"], None, 2),
            ("flags", TRAIN, ["--preset", "nope"], None, 2),
            ("flags", ROLLOUT, [*SMALL_ROLLOUT, "--num-rollouts", "0"], None, 2),
            ("flags", f"{BENCH} nope", [], None, 2)]
    return out


def output_cases() -> list[tuple]:
    """--out (and --ttq-out) that cannot be written: a file, a path under a file, an empty string, a read-only folder."""
    def file_(tmp):
        (tmp / "f").write_text("x")
        return tmp / "f"

    def under(tmp):
        (tmp / "f").write_text("x")
        return tmp / "f" / "sub"

    def readonly(tmp):
        (tmp / "ro").mkdir(mode=0o500)
        return tmp / "ro" / "sub"

    def folder(tmp):
        (tmp / "d").mkdir()
        return tmp / "d"

    places = {"an existing file": file_, "a path under a file": under, "empty": lambda tmp: ""}
    if os.geteuid() != 0:  # root ignores folder permissions
        places["a read-only folder"] = readonly
    clis = {TRAIN: TINY, ROLLOUT: SMALL_ROLLOUT, SWEEP: SMALL_SWEEP}
    out = []
    for prog, base in clis.items():
        for name, where in places.items():
            out.append(("output paths", prog, base, ("--out", where), 2))
    for sub in ("sim", "train"):
        out.append(("output paths", f"{BENCH} {sub}", ["--quick"], ("--out", folder), 2))
        out.append(("output paths", f"{BENCH} {sub}", ["--quick"], ("--out", under), 2))
        out.append(("output paths", f"{BENCH} {sub}", ["--quick"], ("--out", lambda tmp: ""), 2))
    out.append(("output paths", f"{BENCH} train", ["--quick"], ("--ttq-out", folder), 2))
    return out


def run_folder_cases() -> list[tuple]:
    """--resume on damaged, foreign, locked or existing run folders, and flags that --resume would ignore."""
    ck, cfg, run = checkpoint.CHECKPOINT, checkpoint.CONFIG, checkpoint.RUN
    damage = {
        "no such folder": lambda d: shutil.rmtree(d),
        "no checkpoint or config": lambda d: ((d / ck).unlink(), (d / cfg).unlink()),  # config alone: resumable
        "checkpoint bit flip": lambda d: _flip(d / ck, -50),
        "checkpoint header bit flip": lambda d: _flip(d / ck, 3),
        "checkpoint truncated": lambda d: (d / ck).write_bytes((d / ck).read_bytes()[:4000]),
        "checkpoint empty": lambda d: (d / ck).write_bytes(b""),
        "checkpoint is JSON": lambda d: (d / ck).write_text("{}"),
        "config empty": lambda d: (d / cfg).write_text(""),
        "config NaN": lambda d: (d / cfg).write_text('{"td3": {"gamma": NaN}}'),
        "config Infinity": lambda d: _edit_json(d / cfg, _set("td3", "gamma", 1e999)),
        "config not UTF-8": lambda d: (d / cfg).write_bytes(b"\xff\xfe{"),
        "config truncated": lambda d: (d / cfg).write_text((d / cfg).read_text()[:100]),
        "config a list": lambda d: (d / cfg).write_text("[1, 2]"),
        "config unknown field": lambda d: _edit_json(d / cfg, lambda c: c.__setitem__("nope", 1)),
        "config gamma 5": lambda d: _edit_json(d / cfg, _set("td3", "gamma", 5.0)),
        "config batch_size a string": lambda d: _edit_json(d / cfg, _set("td3", "batch_size", "big")),
        "config num_envs 2.5": lambda d: _edit_json(d / cfg, lambda c: c.__setitem__("num_envs", 2.5)),
        "config observation unknown": lambda d: _edit_json(d / cfg, _set("env", "observation", "raw")),
        "config other hidden widths": lambda d: _edit_json(d / cfg, _set("td3", "actor_hidden", [8, 8])),
        "config other num_envs": lambda d: _edit_json(d / cfg, lambda c: c.__setitem__("num_envs", 8)),
        "run.json missing": lambda d: (d / run).unlink(),
        "run.json seed a string": lambda d: (d / run).write_text('{"seed": "x", "save_buffer": true}'),
        "run.json garbage": lambda d: (d / run).write_text("seed=1"),
    }
    out = [("run folders", TRAIN, ["--resume", "{run}", "--no-progress"], ("damage", f), 2) for f in damage.values()]
    out += [("run folders", TRAIN, ["--resume", "{run}", *extra], None, 2)
            for extra in (["--seed", "3"], ["--out", "x"], ["--preset", "paper"], ["--gamma", "0.9"],
                          ["--overwrite"], ["--no-save-buffer"])]
    out += [("run folders", TRAIN, [*TINY, "--out", "{run}"], None, 2),
            ("run folders", TRAIN, ["--resume", "{run}", "--no-progress"], ("lock", None), 2),
            ("run folders", TRAIN, [*TINY, "--out", "{run}", "--overwrite"], ("lock", None), 2)]
    return out


def nonsense_cases() -> list[tuple]:
    """Inputs that used to be accepted silently."""
    return [("silent nonsense", TRAIN, [*TINY, "--out", ""], None, 2),
            ("silent nonsense", TRAIN, ["--resume", ""], None, 2),
            ("silent nonsense", TRAIN, [*TINY, "--eval-horizon", "0.05", "--out", "o"], None, 2),
            ("silent nonsense", TRAIN, [*TINY, "--actor-hidden", "", "--out", "o"], None, 2),
            ("silent nonsense", TRAIN, [*TINY, "--critic-hidden", ",", "--out", "o"], None, 2),
            ("silent nonsense", ROLLOUT, [*SMALL_ROLLOUT, "--devices", "3", "--out", "o"], None, 2),
            ("silent nonsense", f"{BENCH} sim", ["--quick", "--devices", "3", "--out", "o.json"], None, 2)]


def sweep_cases() -> list[tuple]:
    """Sweep specs of the wrong type or encoding, huge seed counts, distributed runs without a coordinator."""
    def spec(text: str | bytes):
        def write(tmp):
            p = tmp / "spec.json"
            p.write_bytes(text if isinstance(text, bytes) else text.encode())
            return p
        return write

    specs = ['{"seed": "x", "grid": {"actor_lr": [0.001]}}', '{"sample_seed": [1], "grid": {"actor_lr": [0.001]}}',
             '{"preset": 3, "grid": {"actor_lr": [0.001]}}', '{"preset": "nope"}', '{"seeds": 100000000000}',
             '{"grid": {"actor_lr": "fast"}}', '{"grid": {"no_such_field": [1]}}', '{"random": {"actor_lr": "x"}}',
             '[1, 2]', '{"grid": {"actor_lr": [NaN]}}', '{"grid": {"actor_lr": [0.001]}', b"\xff\xfe\x00{",
             '{"num_samples": -3, "random": {"actor_lr": "uniform:0:1"}}', '{"unknown_key": 1}']
    out = [("sweep specs", SWEEP, ["--spec", "{spec}", "--out", "o", "--dry-run"], ("spec", spec(s)), 2)
           for s in specs]
    out += [("sweep specs", SWEEP, ["--preset", "tiny", "--grid", g, "--out", "o", "--dry-run"], None, 2)
            for g in ("actor_lr", "actor_lr=", "actor_lr=a,b", "nope=1,2", "batch_size=16,32")]
    out += [("sweep specs", SWEEP, ["--preset", "tiny", "--random", r, "--out", "o", "--dry-run"], None, 2)
            for r in ("actor_lr=normal:0:1", "actor_lr=uniform:1", "actor_lr=loguniform:0:1", "actor_lr=uniform:2:1")]
    out += [("sweep specs", SWEEP, [*SMALL_SWEEP, "--seeds", s, "--out", "o", "--dry-run"], None, 2)
            for s in ("0", "100000000000", "1-", "a,b", "5-1")]
    out += [("sweep specs", SWEEP, [*SMALL_SWEEP, "--distributed", "--out", "o"], None, 2),
            ("sweep specs", SWEEP, [*SMALL_SWEEP, "--distributed", "--coordinator-address", "127.0.0.1:1",
                                    "--num-processes", "2", "--process-id", "1", "--coordinator-timeout", "3",
                                    "--out", "o"], None, 2)]
    return out


def fault_cases() -> list[tuple]:
    """A disk that fills up mid-run (a 200 kB tmpfs: the second checkpoint no longer fits beside the first; only where
    this process may mount one)."""
    return [("faults", TRAIN, [*TINY, "--out", "{disk}/run"], ("disk", None), 1)]


CLASSES = {"flags": flag_cases, "output paths": output_cases, "run folders": run_folder_cases,
           "silent nonsense": nonsense_cases, "sweep specs": sweep_cases, "faults": fault_cases}


def _mount_small_disk(path: Path) -> bool:
    path.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def run_case(case: tuple, reference: Path, tmp: Path) -> dict:
    """Set the case up in `tmp`, run the CLI, check the contract."""
    klass, prog, args, setup, expected = case
    args = list(args)
    lock = None
    if "{run}" in " ".join(args):
        shutil.copytree(reference, tmp / "run")
        args = [str(tmp / "run") if a == "{run}" else a for a in args]
    if setup is not None:
        kind, fn = setup
        if kind == "damage":
            fn(tmp / "run")
        elif kind == "lock":
            lock = files.RunLock(tmp / "run").__enter__()
        elif kind == "spec":
            args = [str(fn(tmp)) if a == "{spec}" else a for a in args]
        elif kind == "disk":
            if not _mount_small_disk(tmp / "disk"):
                return {"class": klass, "command": prog, "args": args, "skipped": "cannot mount a tmpfs here"}
            args = [a.replace("{disk}", str(tmp / "disk")) for a in args]
        else:  # a flag whose value is a prepared path
            args += [kind, str(fn(tmp))]
    cmd = [sys.executable, "-m", *prog.split(" "), *args]
    try:
        done = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=300,
                              env={**os.environ, "AUVJAX_COMPILE_CACHE": os.environ.get("AUVJAX_COMPILE_CACHE",
                                                                                         str(tmp / "cache"))})
        code, err = done.returncode, done.stderr
    except subprocess.TimeoutExpired:
        code, err = None, "timed out after 300 s"
    finally:
        if lock is not None:
            lock.__exit__(None, None, None)
        if setup is not None and setup[0] == "disk":
            subprocess.run(["umount", str(tmp / "disk")], capture_output=True)
    errors = [line for line in err.strip().splitlines() if "error:" in line]
    ok = code == expected and "Traceback" not in err and len(errors) == 1 and \
        (expected == 1 or len(err.strip().splitlines()) == 1)
    return {"class": klass, "command": prog, "args": args, "exit": code, "expected": expected,
            "error": errors[0] if errors else (err.strip().splitlines() or [""])[-1],
            "meets_contract": ok}


def markdown(res: dict) -> str:
    """Counts per class, then every case."""
    lines = report.header("Bad inputs and faults", "python experiments/bad_inputs.py", prov=res.get(report.KEY))
    lines += report.paragraph("Contract: one stderr line `<command>: error: ...`, no traceback, exit 2 (exit 1 for a "
                              "fault mid-run).")
    lines += report.table(["class", "cases", "meet the contract", "skipped"],
                          [[k, c["cases"], c["meet"], c["skipped"]] for k, c in res["classes"].items()]
                          + [["**all**", res["cases"], res["meet"], res["skipped"]]])

    def case(r):
        args = " ".join(a if a else '""' for a in r["args"]).replace("|", "\\|")
        mark = "" if r.get("meets_contract", True) else " **(fails)**"
        return [r["class"], r["command"], f"`{args}`", f"{r.get('exit', '-')}{mark}",
                r.get("skipped") or (r["error"] or "").replace("|", "\\|")[:160]]

    lines += [""] + report.table(["class", "command", "arguments", "exit", "error line"], map(case, res["per_case"]))
    return report.document(lines)


def main(argv=None) -> int:
    """Run every case (or one class) and write the results."""
    p = cli.ArgumentParser(prog="python experiments/bad_inputs.py", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="experiments/results", help="output folder [experiments/results]")
    p.add_argument("--only", choices=sorted(CLASSES), default=None, help="one class of cases")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        out = files.ensure_dir(args.out)
    except files.OutputError as err:
        cli.fail(p.prog, f"argument --out: {err}")
    work = Path(tempfile.mkdtemp(prefix="auvjax-bad-"))
    reference = work / "reference"
    subprocess.run([sys.executable, "-m", TRAIN, *TINY, "--out", str(reference)], check=True, capture_output=True)
    cases = [c for k, make in CLASSES.items() if args.only in (None, k) for c in make()]
    per_case, t0 = [], time.perf_counter()
    for i, case in enumerate(cases):
        tmp = work / f"case{i}"
        tmp.mkdir()
        per_case.append(run_case(case, reference, tmp))
        shutil.rmtree(tmp, ignore_errors=True)
        verdict = "skip" if "skipped" in per_case[-1] else "ok" if per_case[-1]["meets_contract"] else "FAIL"
        print(f"{i + 1}/{len(cases)} {verdict} {case[1]} {' '.join(map(str, per_case[-1]['args']))}", file=sys.stderr)
    classes: dict[str, dict] = {}
    for r in per_case:
        c = classes.setdefault(r["class"], {"cases": 0, "meet": 0, "skipped": 0})
        c["cases"] += 1
        c["skipped"] += "skipped" in r
        c["meet"] += bool(r.get("meets_contract"))
    res = {"cases": len(per_case), "meet": sum(c["meet"] for c in classes.values()),
           "skipped": sum(c["skipped"] for c in classes.values()), "classes": classes,
           "cpu": f"{cpu_model()}, {os.cpu_count()} cores", "seconds": time.perf_counter() - t0, "per_case": per_case}
    report.write(out / "bad_inputs.json", res, markdown, compact=True)
    shutil.rmtree(work, ignore_errors=True)
    print(markdown(res).split("\n\n| class | command")[0])
    return 0 if res["meet"] + res["skipped"] == res["cases"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
