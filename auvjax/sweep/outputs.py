"""The sweep folder: claimed before any work (created, proven writable, locked, an earlier sweep refused unless
overwriting), then every file written atomically and as strict JSON through `auvjax.files`."""
from __future__ import annotations

import contextlib
import csv
import io
from pathlib import Path

import jax
from flax import serialization

from auvjax import checkpoint, config, files, report
from auvjax.sweep.members import Member
from auvjax.sweep.plot import plot_ratio
from auvjax.sweep.ranking import LEVEL
from auvjax.config import json_value
from auvjax.sweep.spec import REPORT_STREAM, SELECT_STREAM, SweepSpec

BEST = "best"
CURVES = "curves.jsonl"
REDUCTION_PNG = "reduction.png"
# Everything a sweep writes (best/ as the run folder checkpoint.save fills); any of them marks a sweep folder.
OUTPUTS = ("members.csv", "members.json", "settings.csv", "settings.json", CURVES, "actors.msgpack",
           "best_config.json", checkpoint.CONFIG, REDUCTION_PNG, "sweep.json",
           *(f"{BEST}/{name}" for name in (checkpoint.CONFIG, checkpoint.CHECKPOINT, checkpoint.RUN, "eval.json")))


def _claim(out: Path, overwrite: bool, stack: contextlib.ExitStack) -> None:
    """Create `out`, prove it writable, lock it (held by `stack`), refuse or clear an earlier sweep's outputs."""
    files.ensure_dir(out)
    stack.enter_context(files.RunLock(out))
    found = [name for name in OUTPUTS if (out / name).exists()]
    if found and not overwrite:
        raise files.OutputError(f"{out} already holds a sweep ({found[0]}); give --overwrite to replace it, or "
                                "another --out")
    for name in found:
        (out / name).unlink()
    files.ensure_dir(out / BEST)
    files.write_text(out / CURVES, "")


@contextlib.contextmanager
def claim(out: Path | None, overwrite: bool = False, agree=lambda ok: ok):
    """Hold the sweep folder `out` for the `with` block (None: nothing to hold); `files.OutputError` (one line)
    when it cannot be used. `agree(ok)` tells every process whether the claim worked (for several processes,
    where only process 0 claims), so all of them stop together."""
    with contextlib.ExitStack() as stack:
        error = None
        if out is not None:
            try:
                _claim(Path(out), overwrite, stack)
            except files.OutputError as err:
                error = err
        if not agree(error is None):
            raise error or files.OutputError("process 0 could not use the output folder (see its error)")
        yield


def csv_text(rows: list[dict]) -> str:
    """CSV of dict rows (columns in order of first appearance; tuples and lists as a/b/c, None as empty)."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    cell = lambda v: "" if v is None else "/".join(map(str, v)) if isinstance(v, (list, tuple)) else v
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: cell(r.get(k)) for k in keys})
    return buffer.getvalue()


def settings_rows(ranked: list[dict], members: list[Member]) -> list[dict]:
    """settings.csv/json rows: rank, setting, its swept values, then its statistics (see `ranking`)."""
    out = []
    for s in ranked:
        values = {k: json_value(v) for k, v in members[s["members"][0]].values.items()}
        out.append({"rank": s["rank"], "setting": s["setting"], **values,
                    **{k: v for k, v in s.items() if k not in ("rank", "setting")}})
    return out


def ranking_summary(ranked: list[dict], best: dict, select: str) -> dict:
    """sweep.json's `ranking` block: criterion, the best setting and member, and who is indistinguishable."""
    return {"stream": SELECT_STREAM, "select": select, "ci_level": LEVEL,
            "criterion": "fewest extra diverged LRL rollouts (beyond L's), then the highest mean over seeds of the "
                         "score (mean over x, y, psi of the paired median MSE reduction)",
            "ci": "exact Student t over seeds; differences to the best setting paired by seed (Welch where fewer "
                  "than two seeds are shared)",
            "best_setting": ranked[0]["setting"], "best_member": best["member"], "best_seed": best["seed"],
            "num_settings": len(ranked),
            "indistinguishable_from_best": [s["setting"] for s in ranked[1:] if s["indistinguishable_from_best"]],
            "undecided": [s["setting"] for s in ranked[1:] if s["indistinguishable_from_best"] is None]}


def write_outputs(out: Path, spec: SweepSpec, members: list[Member], result, best_state, mesh,
                  plot: bool = True) -> None:
    """members.csv/json, settings.csv/json, actors.msgpack, best_config.json + config.json, best/, reduction.png,
    sweep.json (curves.jsonl is appended while training)."""
    rows, ranked = result.rows, result.ranked
    files.write_json(out / "members.json", [{**r, "eval": e} for r, e in zip(rows, result.evals)], indent=1)
    files.write_text(out / "members.csv", csv_text(rows))
    settings = settings_rows(ranked, members)
    files.write_json(out / "settings.json", settings, indent=1)
    files.write_text(out / "settings.csv", csv_text(settings))
    files.write_bytes(out / "actors.msgpack", serialization.msgpack_serialize(
        {str(k): v for k, v in result.actors.items()}))
    best_member = members[result.best["member"]]
    cfg_dict = config.config_to_dict(best_member.cfg)
    for name in ("best_config.json", checkpoint.CONFIG):
        files.write_json(out / name, cfg_dict)
    checkpoint.save(out / BEST, best_state, best_member.cfg, include_buffer=False, seed=best_member.seed)
    report.write(out / BEST / "eval.json", {**result.best_test, "seed": best_member.seed,
                                                "member": best_member.index, "setting": best_member.setting,
                                                "values": {k: json_value(v) for k, v in best_member.values.items()}})
    swept = list(dict.fromkeys(k for m in members for k in m.values))
    report.write(out / "sweep.json", {**spec.to_dict(), "swept": swept, "num_members": len(members),
                                          "num_settings": len(ranked), "select_stream": SELECT_STREAM,
                                          "report_stream": REPORT_STREAM,
                                          "ranking": ranking_summary(ranked, result.best, spec.select),
                                          "devices": mesh.size, "processes": jax.process_count(),
                                          "seconds": result.seconds})
    if plot:
        files.write_bytes(out / REDUCTION_PNG, plot_ratio(rows, swept, spec.log_fields(), ranked[0]["setting"],
                                                          spec.select))
