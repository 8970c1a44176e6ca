"""`synthgen render --ray ADDRESS`: the shard tasks run as Ray tasks instead of local renderer processes.

Every node must see the output folder at the same path (a shared filesystem) and have
synthgen installed. Each Ray worker process builds its SampleMaker on its first task and keeps
it for later ones (synthgen.dataset.shard_task.init_worker); it probes Mitsuba's variants
itself, since a node's GPUs are its own. Ray retries a task whose worker process died
(max_retries=2); a task that still fails is booked as a failed try, and run again while the
shard has tries left.
"""

from __future__ import annotations

from collections.abc import Iterator

from synthgen.dataset.shard_task import (
    Booking,
    RenderJob,
    ShardHooks,
    ShardResult,
    ShardTask,
    init_worker,
    render_shard,
)
from synthgen.scene.config import SceneConfig

__all__ = ["ray_init", "run_on_ray"]


def ray_init(address: str) -> None:
    """Connect this driver to the Ray cluster at `address` ("local": start one on this machine).

    Raises:
        RuntimeError: no cluster answers at `address` (one line, naming both ways out:
            `--ray local`, or `ray start --head` then `--ray auto`).
    """
    import ray

    try:
        ray.init(address=None if address == "local" else address, ignore_reinit_error=True, log_to_driver=False)
    except ConnectionError as exc:
        if address == "local":
            raise
        # Ray's own text points at its `--address` flag; keep only what it found, then our options.
        found = " ".join(str(exc).split()).split(". Please")[0].rstrip(".") or type(exc).__name__
        where = "no running Ray cluster found" if address == "auto" else f"cannot connect to a Ray cluster at {address}"
        raise RuntimeError(
            f"--ray {address}: {where} ({found}); use --ray local to start a local cluster here, "
            "or start one with `ray start --head` and rerun with --ray auto"
        ) from None


def _render_shard_in(config: SceneConfig, hooks: ShardHooks, task: ShardTask, out_dir: str) -> ShardResult:
    """A shard task for Ray: the worker process keeps its maker between tasks."""
    init_worker(config, hooks)
    return render_shard(task, out_dir)


def _ray_results(job: RenderJob, tasks: list[ShardTask]) -> Iterator[tuple[ShardTask, ShardResult | BaseException]]:
    """Run shard tasks on the job's Ray cluster; yield (task, result or exception) as they finish."""
    import ray

    if job.ray_address is None:
        raise ValueError("run_on_ray: the job names no Ray cluster (ray_address None)")
    ray_init(job.ray_address)
    remote = ray.remote(num_cpus=1, max_retries=2)(_render_shard_in)
    limit = job.workers if job.workers > 0 else max(1, int(ray.cluster_resources().get("CPU", 1)))
    queue, running = list(tasks), {}
    while queue or running:
        while queue and len(running) < limit:
            task = queue.pop(0)
            running[remote.remote(job.config, job.hooks, task, str(job.out))] = task
        ready, _ = ray.wait(list(running), num_returns=1)
        task = running.pop(ready[0])
        try:
            yield task, ray.get(ready[0])
        except Exception as exc:
            yield task, exc


def run_on_ray(job: RenderJob, tasks: list[ShardTask], booking: Booking) -> None:
    """Render `tasks` on the job's Ray cluster, booking each result, in rounds until every task is booked."""
    pending = list(tasks)
    while pending:
        pending = [task for task, result in _ray_results(job, pending) if not booking.book(task, result)]
