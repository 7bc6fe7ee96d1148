"""`scope detect --workers N` and `--ray ADDRESS`: the batch's inputs as Ray tasks.

The second executor of the one batch runner (`batch.Batch.run` is the first): this process
names every input's outputs (`Batch.plan`) and decides what `--skip-existing` skips, exactly
as a local run does; each remaining input becomes a task that builds the same stages from the
same `DetectJob` and runs `Batch.process` on it, so status, files and failure rules are the
local run's. Records stream out as tasks finish.

- **Where files go.** By default workers commit into the output folder themselves (a local
  disk, or storage every node shares). With `return_outputs`, a worker writes into a scratch
  folder of its own and returns the files' bytes; this process commits them, all of an input's
  files together, the summary last.
- **Faults.** A worker process that dies mid-task (killed, out of memory) has its task run
  again by Ray (up to `RETRIES` times); what it left behind is swept when the run ends. An
  input that fails (a bad video) returns its failed record and is not run again.
- **Ctrl-C** cancels every task, stops the local Ray, and sweeps the cancelled tasks'
  temporary files, so the folder holds finished inputs only.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

from tqdm import tqdm

from scopecli import batch
from scopecli.core.errors import ScopeError
from scopecli.core.files import publish, temporary_name

log = logging.getLogger("scope")

RETRIES = 3  # runs of a task whose worker process died, after the first
KILL_ONCE = "SCOPE_TEST_KILL_WORKER_ONCE"  # tests only: a marker file; the first task to see it missing dies


@dataclass(frozen=True)
class Cluster:
    """Where and how the tasks run."""

    workers: int | None = None  # a local Ray of this many CPUs, started for the run
    address: str | None = None  # an existing cluster ("auto": RAY_ADDRESS)
    task_cpus: float = 1.0  # CPUs each task asks for; the detector's and policy's threads follow it
    task_gpus: float = 0.0  # the fraction of a GPU each task asks for (a CUDA device)
    return_outputs: bool = False  # workers return the files' bytes; this process commits them


def need_ray():
    """Ray, or the one line that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ScopeError("--workers and --ray need Ray: pip install 'scope-aerial[ray]'") from None
    return ray


_RUNNERS: dict[str, batch.Batch] = {}  # per worker process: one runner per job, its models loaded once


def _die_once() -> None:
    marker = os.environ.get(KILL_ONCE)
    if marker and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)


def _files(path: Path) -> dict[str, bytes]:
    """A file's bytes, or a folder's files' bytes by name inside it."""
    if path.is_dir():
        return {f"{path.name}/{f.name}": f.read_bytes() for f in sorted(path.iterdir())}
    return {path.name: path.read_bytes()}


def _task(job: object, item: batch.Item, return_outputs: bool) -> tuple[dict, dict[str, bytes]]:
    """One input, in a worker: the record, and with `return_outputs` its files' bytes."""
    key = json.dumps([str(job.output), job.o], sort_keys=True, default=str)
    if key not in _RUNNERS:
        _RUNNERS[key] = job.runner(*job.stages(), sweep=False)  # the driver sweeps: pids are per machine
    runner = _RUNNERS[key]
    runner.on_frame = lambda frames: frames == 3 and _die_once()
    if not return_outputs:
        return runner.process(item), {}
    scratch = Path(tempfile.mkdtemp(prefix="scope-task-"))
    try:
        local = batch.Item(item.path, {k: scratch / p.name for k, p in item.targets.items()})
        record = runner.process(local)
        files = {}
        for key, path in local.targets.items():
            if key != batch.SUMMARY and Path(path).exists():
                files.update(_files(Path(path)))
        return record, files
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _commit(runner: batch.Batch, item: batch.Item, record: dict, files: dict[str, bytes]) -> dict:
    """A returned input's files into the output folder, together, the summary (rewritten with
    the paths here) last; the record as a local run gives it."""
    if record.get("outputs"):
        record = {**record, "outputs": {k: str(p) for k, p in item.targets.items() if k in record["outputs"]}}
    pairs, temps = [], []
    try:
        folders: dict[str, Path] = {}
        for name, data in files.items():
            folder, _, inner = name.rpartition("/")
            if folder:
                if folder not in folders:
                    folders[folder] = temporary_name(runner.output / folder)
                    folders[folder].mkdir()
                    temps.append(folders[folder])
                    pairs.append((folders[folder], runner.output / folder))
                (folders[folder] / inner).write_bytes(data)
            else:
                temp = temporary_name(runner.output / name)
                temps.append(temp)
                temp.write_bytes(data)
                pairs.append((temp, runner.output / name))
        if batch.SUMMARY in item.targets and record.get("status") in ("ok", "partial"):
            temp = temporary_name(item.targets[batch.SUMMARY])
            temps.append(temp)
            temp.write_text(batch.summary_text(record))
            pairs.append((temp, item.targets[batch.SUMMARY]))
        publish(pairs)
    except OSError as exc:
        for temp in temps:
            shutil.rmtree(temp, ignore_errors=True) if temp.is_dir() else temp.unlink(missing_ok=True)
        message = f"{item.path}: cannot write ({exc.strerror or exc})"
        log.error(message)
        return {"input": item.path, "status": "failed", "error": message, "outputs": {}}
    return record


def run(job: object, runner: batch.Batch, items: list[batch.Item], cluster: Cluster,
        interrupt: batch.Interrupt) -> Iterator[dict]:
    """Every input's record, as its task finishes (skipped ones first)."""
    ray = need_ray()
    if cluster.address:
        ray.init(address=None if cluster.address == "auto" else cluster.address, log_to_driver=False,
                 configure_logging=False)  # None: RAY_ADDRESS
    else:
        ray.init(num_cpus=cluster.workers, num_gpus=None if cluster.task_gpus else 0, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
    threads = job.o["threads"] or max(1, int(cluster.task_cpus))  # the detector's threads follow the task's CPUs
    worker_job = replace(job, o={**job.o, "threads": threads}, quiet=True)
    task = ray.remote(_task).options(num_cpus=cluster.task_cpus, num_gpus=cluster.task_gpus, max_retries=RETRIES)
    bar = tqdm(total=len(items), desc="inputs", unit="input", file=sys.stderr, disable=runner.quiet)
    pending: dict = {}
    frames = 0
    try:
        shared_job = ray.put(worker_job)
        for item in items:
            skipped = runner.skip_record(item) if item.targets else None
            if skipped is not None:
                bar.update(1)
                yield skipped
            else:
                pending[task.remote(shared_job, item, cluster.return_outputs)] = item
        while pending:
            interrupt.check()
            done, _ = ray.wait(list(pending), num_returns=1, timeout=0.2)
            for ref in done:
                item = pending.pop(ref)
                record, files = ray.get(ref)
                if cluster.return_outputs:
                    record = _commit(runner, item, record, files)
                if record.get("error"):
                    log.error(record["error"])
                frames += record.get("frames", 0) or 0
                bar.update(1)
                bar.set_postfix(frames=frames)
                yield record
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        bar.close()
        ray.shutdown()
        batch.sweep_partials(runner.output)  # what killed or cancelled workers left
