"""The batch driver: every run of a catalogue as one Ray task (``studio.recipe.fit_run``:
reconstruct + evaluate into ``OUT/<run>/``), the rows collected into ``OUT/results.csv``.

Ray is imported only when there is something to run (``pip install -e ".[batch]"``). Without
``--address`` Ray starts on this machine alone, on loopback (``ray.init(address="local",
_node_ip_address="127.0.0.1")``: a plain ``ray.init()`` would join ``RAY_ADDRESS`` or a cluster
started earlier); ``--address auto`` or ``HOST:PORT`` joins a running cluster. Each task gets
a fresh worker process (``max_calls=1``) whose environment sets ``OMP_NUM_THREADS`` to the
task's CPUs and the OpenMP wait policy before torch loads.
"""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from studio.batch.catalogue import BatchRun, read_catalogue, runs_of
from studio.batch.results import read_finished, write_results
from studio.runfolder import RunFolder


def _one_line(e: BaseException) -> str:
    return " ".join(f"{type(e).__name__}: {e}".split())[:500]


def run_task(spec: dict) -> dict:
    """The body of one Ray task (also callable without Ray): fit and score one run.

    Writes ``task.json`` (pid, host, start; then seconds and status) into the run folder, so a
    person (or a test) can see which process runs it. Never raises for a failed run: returns
    {"status": "failed", "error": one line} instead; a killed worker is caught by the driver.
    """
    import socket

    from studio.recipe import RunSpec, fit_run

    folder = RunFolder(spec["out"])
    task = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), "status": "running"}
    folder.write_json(RunFolder.TASK, task)
    t0 = time.perf_counter()
    try:
        metrics = fit_run(RunSpec(**spec))
    except Exception as e:  # noqa: BLE001 - a failed run is a row, not a crash of the batch
        task.update(status="failed", error=_one_line(e), seconds=time.perf_counter() - t0, traceback=traceback.format_exc())
        folder.write_json(RunFolder.TASK, task)
        return {"status": "failed", "error": task["error"], "seconds": task["seconds"]}
    task.update(status="ok", seconds=metrics["seconds"])
    folder.write_json(RunFolder.TASK, task)
    scalars = {k: v for k, v in metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
               and k not in ("seconds", "fit_seconds", "iterations")}  # as a rerun reads metrics.json back
    return {"status": "ok", "error": "", "seconds": metrics["seconds"], "iterations": metrics["iterations"],
            "faces": metrics["faces"], "metrics": scalars}


@dataclass
class Batch:
    """Reconstruct every dataset of a catalogue (for every --sweep value) on Ray, score each
    run, and tabulate them in OUT/results.csv and OUT/results.md."""

    catalogue: tyro.conf.Positional[Path]
    """A folder whose subfolders are datasets, or a CSV file with the columns name,data
    (optional: gt_mesh, preset, set with semicolon-separated KEY=VALUE), paths relative to it."""
    out: Path = Path("runs/batch")
    """Folder of the run folders (OUT/<run>/) and the tables."""
    address: str | None = None
    """Ray cluster to join: auto or HOST:PORT (default: a Ray started on this machine only, on loopback)."""
    cpus_per_task: int | None = None
    """CPUs (and OpenMP threads) of each run (default: all cores of the largest machine, so runs do not fight over threads)."""
    method: Literal["mesh", "nerf"] = "mesh"
    """Every run's method: mesh (Neural Deferred Shading) or nerf (the volumetric baseline)."""
    preset: str = "default"
    """Preset of the entries that name none."""
    iterations: int | None = None
    """Override the preset's iteration count (the schedule scales with it)."""
    set: tuple[str, ...] = ()
    """section.field=value overrides for every run, after the catalogue's own."""
    sweep: tuple[str, ...] = ()
    """KEY=V1,V2,...: run every entry for each value (several: their product); runs are named <entry>__<key>=<value>...."""
    holdout: int = 8
    """Leave every k-th view out of training and score on those (0: score the training views)."""
    downscale: float = 1.0
    """Divide every dataset's resolution by this factor."""
    pixel_offset: float = 0.0
    """The datasets' pixel convention (see reconstruct --pixel-offset)."""
    device: str = "cpu"
    """Torch device of each task (cuda: each task also asks Ray for one GPU)."""
    samples: int = 100_000
    """Surface samples per mesh for the distances to a catalogue entry's gt_mesh."""
    force: bool = False
    """Redo every run (default: keep runs whose folder holds metrics.json; retry failed ones)."""
    max_retries: int = 0
    """Times Ray reruns a task whose worker died (Ray's own default would be 3): 0 reports it as failed at once."""

    def specs(self) -> tuple[list[BatchRun], dict[str, dict]]:
        """The runs and their task specs; checks the batch's own settings (ValueError: exit 2)."""
        self._config(self.preset, self.iterations, self.set)  # a bad --preset / --set is the command's error
        runs = runs_of(read_catalogue(self.catalogue), list(self.sweep))
        out = self.out.resolve()
        specs = {}
        for r in runs:
            specs[r.name] = dict(
                name=r.name, data=str(r.entry.data), out=str(out / r.name), preset=r.entry.preset or self.preset,
                iterations=self.iterations, sets=tuple(r.entry.sets) + tuple(self.set) + tuple(r.sets),
                holdout=self.holdout, downscale=self.downscale, pixel_offset=self.pixel_offset,
                gt_mesh=str(r.entry.gt_mesh) if r.entry.gt_mesh else None, device=self.device, samples=self.samples,
                method=self.method,
            )
        return runs, specs

    def _config(self, preset: str, iterations: int | None, sets):
        from studio.recipe import build_config, build_nerf_config

        return (build_nerf_config if self.method == "nerf" else build_config)(preset, iterations, sets)

    def check(self, spec: dict) -> str | None:
        """Why a run cannot start (its dataset does not load, its settings are wrong), or None."""
        from studio.data import load_dataset

        try:
            self._config(spec["preset"], spec["iterations"], spec["sets"])
            load_dataset(spec["data"], downscale=spec["downscale"], holdout=spec["holdout"], pixel_offset=spec["pixel_offset"])
        except Exception as e:  # noqa: BLE001 - any reason a dataset does not load is this run's failure
            return _one_line(e)
        return None

    def run(self) -> int:
        t0 = time.monotonic()
        runs, specs = self.specs()
        out = self.out.resolve()
        out.mkdir(parents=True, exist_ok=True)
        rows: dict[str, dict] = {r.name: {"name": r.name, "data": str(r.entry.data), "status": "pending"} for r in runs}
        todo = []
        for r in runs:
            done = None if self.force else read_finished(out / r.name)
            if done is not None:
                rows[r.name].update(done)
                continue
            why = self.check(specs[r.name])
            if why is not None:
                rows[r.name].update(status="failed", error=why)
                continue
            todo.append(r.name)
        skipped = sum(1 for r in rows.values() if r["status"] == "ok")
        print(f"batch {self.catalogue}: {len(runs)} runs, {skipped} already done, {len(todo)} to run, "
              f"{len(runs) - skipped - len(todo)} failed before starting -> {out}", flush=True)
        write_results(out, list(rows.values()))
        if todo:
            self._run_on_ray(todo, specs, rows, out)
        write_results(out, list(rows.values()))
        failed = [r for r in rows.values() if r["status"] != "ok"]
        print(f"done in {time.monotonic() - t0:.1f} s: {len(rows) - len(failed)} ok, {len(failed)} failed; "
              f"{out / 'results.csv'}, {out / 'results.md'}")
        for r in failed:
            print(f"  failed {r['name']}: {r.get('error', '')}")
        return 1 if failed else 0

    def _run_on_ray(self, todo: list[str], specs: dict[str, dict], rows: dict[str, dict], out: Path) -> None:
        try:
            import ray
        except ImportError:
            raise ValueError('studio batch needs Ray: pip install -e ".[batch]" (or pip install ray)') from None
        from tqdm import tqdm

        if self.address is None:
            ray.init(address="local", num_cpus=os.cpu_count(), _node_ip_address="127.0.0.1", include_dashboard=False,
                     log_to_driver=False)
        else:
            ray.init(address=self.address, log_to_driver=False)
        try:
            largest = max((n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n.get("Alive")), default=0.0)
            cpus = self.cpus_per_task or int(largest)
            if cpus < 1 or cpus > largest:
                raise ValueError(f"--cpus-per-task {cpus}: the largest Ray node has {largest:g} CPUs")
            policy = os.environ.get("OMP_WAIT_POLICY") or ("ACTIVE" if cpus >= largest else "PASSIVE")
            env = {"OMP_NUM_THREADS": str(cpus), "MKL_NUM_THREADS": str(cpus), "OMP_WAIT_POLICY": policy}
            task = ray.remote(
                num_cpus=cpus, num_gpus=1 if self.device.startswith("cuda") else 0, max_calls=1,
                max_retries=self.max_retries, runtime_env={"env_vars": env},
            )(run_task)
            pending = {task.remote(specs[name]): name for name in todo}
            for name in todo:
                rows[name]["status"] = "running"
            bar = tqdm(total=len(todo), unit="run", dynamic_ncols=True)
            t0 = time.monotonic()
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    name = pending.pop(ref)
                    try:
                        rows[name].update(ray.get(ref))
                    except Exception as e:  # noqa: BLE001 - a killed worker or a lost node: this run failed
                        cause = getattr(e, "cause", None) or e
                        rows[name].update(status="failed", error=f"task failed: {_one_line(cause)}")
                    bar.update(1)
                    write_results(out, list(rows.values()))
                n_failed = sum(1 for r in rows.values() if r["status"] == "failed")
                bar.set_postfix_str(f"failed {n_failed}, running {len(pending)}, {time.monotonic() - t0:.0f} s", refresh=True)
            bar.close()
        finally:
            ray.shutdown()
