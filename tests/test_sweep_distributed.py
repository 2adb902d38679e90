"""`--distributed` for real: two processes on this machine joined through jax.distributed (a loopback coordinator
on 127.0.0.1, CPU collectives over gloo), the population sharded across them (one CPU device each).

The reference is the same sweep in one process with the host split into two devices (`--devices 2`): the same
per-device blocks of members, so the same compiled per-device program. Tolerance 1e-5 relative (as in
tests/test_sweep.py); in practice the two agree bit for bit. Only process 0 writes: process 1 gets its own --out,
which must not even be created.
"""
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from flax import serialization

from tests.test_sweep import TOL, _close, _leaves

pytestmark = pytest.mark.slow  # a sweep in two processes

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--preset", "tiny", "--grid", "actor_lr=1e-3,5e-3", "--seeds", "3", "--no-progress", "--no-plot"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(*argv) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "auvjax.sweep", *ARGS, *argv], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_two_processes_equal_one_process_and_only_process_0_writes(tmp_path):
    """Mistakes: every process training the whole population (or the same shard), the shards gathered in the
    wrong order (members swapped), or process 1 writing outputs (two writers racing on one shared folder)."""
    address = f"127.0.0.1:{_free_port()}"
    dist = ["--distributed", "--coordinator-address", address, "--num-processes", "2", "--coordinator-timeout", "60"]
    procs = [_start(*dist, "--process-id", str(i), "--out", str(tmp_path / f"dist{i}")) for i in (0, 1)]
    procs.append(_start("--devices", "2", "--out", str(tmp_path / "one")))
    try:
        done = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (_, err) in zip(procs, done):
        assert p.returncode == 0, err
    assert "on 2 device(s) (2 process(es))" in done[0][1] and "best member" in done[0][0]
    assert "best member" not in done[1][0] and not (tmp_path / "dist1").exists()  # process 1 writes nothing
    dist_out, one_out = tmp_path / "dist0", tmp_path / "one"
    sweep_json = json.loads((dist_out / "sweep.json").read_text())
    assert (sweep_json["processes"], sweep_json["devices"]) == (2, 2)
    got, ref = (json.loads((d / "members.json").read_text()) for d in (dist_out, one_out))
    assert len(got) == len(ref) == 6
    for g, r in zip(got, ref):
        assert (g["member"], g["seed"], g["actor_lr"]) == (r["member"], r["seed"], r["actor_lr"])
        for k, v in r.items():
            if k.startswith(("L_", "LRL_", "red_")) or k in ("score", "train_reward", "paired_n"):
                assert _close(g[k], v), (k, g[k], v)
    actors = [serialization.msgpack_restore((d / "actors.msgpack").read_bytes()) for d in (dist_out, one_out)]
    for i in range(6):
        for x, y in zip(_leaves(actors[0][str(i)]), _leaves(actors[1][str(i)])):
            np.testing.assert_allclose(x, y, rtol=TOL, atol=TOL)
    assert json.loads((dist_out / "best" / "eval.json").read_text())["member"] == \
        json.loads((one_out / "best" / "eval.json").read_text())["member"]
