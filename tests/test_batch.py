"""``studio batch`` on a real Ray (no mock), local and as a cluster, kept on loopback: every
run of Ray here happens inside a network namespace of its own that has only ``lo``
(``unshare -n``), so that Ray's services cannot listen on the machine's interfaces."""

from __future__ import annotations

import csv
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scene_utils import make_scene
from studio.batch import CatalogueError, read_catalogue, runs_of
from studio.batch.results import RESULT_COLUMNS

RAY = pytest.importorskip("ray", reason="studio batch needs Ray: pip install -e '.[batch]'")


def _namespace_reason() -> str | None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip (iproute2) not found"
    r = subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot make a network namespace here ({r.stderr.strip() or r.returncode}; needs root)"
    return None


NS_REASON = _namespace_reason()
needs_ns = pytest.mark.skipif(NS_REASON is not None, reason=f"no loopback-only namespace: {NS_REASON}")
TINY = ["--preset", "fast", "--holdout", "3", "--samples", "4000", "--set", "init.kind=sphere", "init.sphere_subdivisions=2"]


@pytest.fixture(scope="module")
def catalogue(tmp_path_factory):
    """Three tiny scenes, the last with a corrupt image."""
    root = tmp_path_factory.mktemp("catalogue")
    for name in ("alpha", "beta", "gamma"):
        make_scene(root / name, n_views=6, size=32)
    bad = sorted((root / "gamma" / "views").glob("*.png"))[2]
    bad.write_bytes(b"not a png at all")
    return root


@pytest.fixture
def ray_env(tmp_path):
    """Environment of the Ray processes: a token file of our own (mode 600), no usage stats."""
    token = tmp_path / "ray_auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    env = dict(os.environ, RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0", PYTHONUNBUFFERED="1")
    env.pop("RAY_ADDRESS", None)
    return env


def stop_ray() -> None:
    """Stop every Ray process of this machine (the tests run one Ray at a time)."""
    subprocess.run([str(Path(sys.executable).with_name("ray")), "stop", "--force"], capture_output=True, timeout=60)


def in_namespace(script: str, env: dict, timeout: float = 400) -> subprocess.CompletedProcess:
    """Run a shell script inside a new network namespace with only loopback up; on a timeout
    its processes and any Ray it started are stopped before the test fails."""
    proc = subprocess.Popen(["unshare", "-n", "sh", "-c", "ip link set lo up && " + script], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        stop_ray()
        raise AssertionError(f"timed out after {timeout} s:\n{out}\n{err}") from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def batch_cmd(catalogue: Path, out: Path, *extra: str) -> str:
    args = [sys.executable, "-m", "studio", "batch", str(catalogue), "--out", str(out), *TINY, *extra]
    return " ".join(f"'{a}'" for a in args)


def read_rows(out: Path) -> tuple[list[str], dict[str, dict]]:
    with open(out / "results.csv", newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames), {r["name"]: r for r in reader}


def check_table(out: Path) -> dict[str, dict]:
    header, rows = read_rows(out)
    assert header[: len(RESULT_COLUMNS)] == list(RESULT_COLUMNS) and all(" " not in h for h in header)
    assert {"iou", "psnr", "ssim"} <= set(header)
    assert set(rows) == {"alpha", "beta", "gamma"}
    for name in ("alpha", "beta"):
        r = rows[name]
        assert r["status"] == "ok" and r["error"] == "", r
        assert 0.0 < float(r["iou"]) <= 1.0 and float(r["seconds"]) > 0 and int(r["iterations"]) == 20
        assert (out / name / "metrics.json").is_file() and (out / name / "mesh.ply").is_file()
    g = rows["gamma"]
    assert g["status"] == "failed" and "gamma" in g["error"] and ".png" in g["error"], g
    assert not (out / "gamma" / "task.json").exists()  # checked in the driver: no task was started
    md = (out / "results.md").read_text()
    assert "2 ok, 1 failed" in md and "| iou |" in md
    return rows


# ------------------------------------------------------------------ catalogue, without Ray
def test_catalogue_csv_paths_sweeps_and_errors(tmp_path, catalogue):
    csv_path = tmp_path / "cat.csv"
    rel = os.path.relpath(catalogue / "alpha", tmp_path)
    csv_path.write_text(f"name,data,preset,set\nfirst,{rel},fast,weights.laplacian=10;seed=2\nsecond,{catalogue / 'beta'},,\n")
    entries = read_catalogue(csv_path)
    assert [e.name for e in entries] == ["first", "second"]
    assert entries[0].data == (catalogue / "alpha").resolve() and entries[0].data.is_absolute()
    assert entries[0].preset == "fast" and entries[0].sets == ("weights.laplacian=10", "seed=2")
    assert entries[1].preset is None and entries[1].sets == ()
    runs = runs_of(entries, ["weights.mask=1,2", "seed=0,1"])
    assert len(runs) == 8 and runs[0].name == "first__weights.mask=1__seed=0"
    assert runs[0].sets == ("weights.mask=1", "seed=0")
    assert [r.name for r in runs_of(read_catalogue(catalogue))] == ["alpha", "beta", "gamma"]
    for text, match in (("data,name2\nx,y\n", "name,data"), ("name,data\n", "no entries"),
                        ("name,data\na,x\na,y\n", "twice"), ("name,data\n../up,x\n", "plain folder name")):
        csv_path.write_text(text)
        with pytest.raises(CatalogueError, match=match) as e:
            read_catalogue(csv_path)
        assert str(csv_path) in str(e.value)
    with pytest.raises(CatalogueError, match="KEY=V1"):
        runs_of(entries, ["weights.mask"])


def test_a_bad_catalogue_exits_2_with_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "studio", "batch", str(tmp_path / "nothing.csv"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "nothing.csv" in r.stderr, r.stderr


# ------------------------------------------------------------------ Ray, in a namespace
@needs_ns
def test_local_batch_then_a_rerun_that_skips_finished_runs(catalogue, tmp_path, ray_env):
    out = tmp_path / "out"
    t0 = time.monotonic()
    r = in_namespace(batch_cmd(catalogue, out, "--iterations", "20", "--cpus-per-task", "1"), ray_env)
    first = time.monotonic() - t0
    assert r.returncode == 1, r.stdout + r.stderr  # one run failed
    rows = check_table(out)
    task = json.loads((out / "alpha" / "task.json").read_text())
    assert task["status"] == "ok" and task["pid"] != os.getpid()
    # the rerun keeps the two ok rows (metrics read back), retries the failed one
    t0 = time.monotonic()
    r = in_namespace(batch_cmd(catalogue, out, "--iterations", "20", "--cpus-per-task", "1"), ray_env)
    again = time.monotonic() - t0
    assert r.returncode == 1 and "2 already done" in r.stdout, r.stdout + r.stderr
    rows2 = check_table(out)
    for name in ("alpha", "beta"):
        assert rows2[name]["iou"] == rows[name]["iou"] and rows2[name]["seconds"] == rows[name]["seconds"]
    print(f"measured: first {first:.1f} s, rerun {again:.1f} s")
    assert again <= 0.5 * first


@needs_ns
def test_cluster_batch_through_ray_start(catalogue, tmp_path, ray_env):
    out = tmp_path / "out"
    ray_bin = Path(sys.executable).with_name("ray")
    port = 26000 + secrets.randbelow(2000)  # a fresh namespace: every port is free
    script = (
        f"trap '{ray_bin} stop --force >/dev/null 2>&1' EXIT; "
        f"{ray_bin} start --head --port {port} --num-cpus 2 --include-dashboard=false --disable-usage-stats "
        f"--node-ip-address 127.0.0.1 >/dev/null && "
        + batch_cmd(catalogue, out, "--iterations", "20", "--cpus-per-task", "1", "--address", f"127.0.0.1:{port}")
    )
    r = in_namespace(script, ray_env)
    assert r.returncode == 1, r.stdout + r.stderr
    check_table(out)
    # more CPUs per task than the largest node has: the command's error
    script = (
        f"trap '{ray_bin} stop --force >/dev/null 2>&1' EXIT; "
        f"{ray_bin} start --head --port {port} --num-cpus 2 --include-dashboard=false --disable-usage-stats "
        f"--node-ip-address 127.0.0.1 >/dev/null && "
        + batch_cmd(catalogue, tmp_path / "out2", "--iterations", "20", "--cpus-per-task", "3", "--address", f"127.0.0.1:{port}")
    )
    r = in_namespace(script, ray_env)
    assert r.returncode == 2 and "cpus-per-task 3" in r.stderr, r.stdout + r.stderr


@needs_ns
def test_a_worker_killed_mid_run_is_a_failed_row_and_the_rest_finish(catalogue, tmp_path, ray_env):
    out = tmp_path / "out"
    cmd = ["unshare", "-n", "sh", "-c", "ip link set lo up && exec " + batch_cmd(
        catalogue, out, "--iterations", "120", "--cpus-per-task", "1")]
    proc = subprocess.Popen(cmd, env=ray_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        task_file = out / "alpha" / "task.json"
        end = time.monotonic() + 120
        while not task_file.is_file() and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.1)
        assert task_file.is_file(), "the task never started"
        pid = json.loads(task_file.read_text())["pid"]
        os.kill(pid, signal.SIGKILL)
        output, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            stop_ray()
    assert proc.returncode == 1, output
    _, rows = read_rows(out)
    assert rows["alpha"]["status"] == "failed" and "task failed" in rows["alpha"]["error"], rows["alpha"]
    assert rows["beta"]["status"] == "ok" and float(rows["beta"]["iou"]) > 0, rows["beta"]
    assert rows["gamma"]["status"] == "failed"
