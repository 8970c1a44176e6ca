"""Training under torchrun: 2 CPU processes (gloo) train the tiny PPN on generated shards, then resume.

What is checked, from the SYNTHGEN_TRAIN_TRACE records each rank writes (train.run.distributed):
the ranks train on disjoint samples within every epoch, end with identical models, rank 0
alone writes checkpoints and TensorBoard events, and a second launch resumes from the checkpoint
and finishes. The shards are uneven on purpose (3 shards for 2 ranks), so the epoch end must agree.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import test_train_run_folder
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from test_train_data import PER_SHARD, SHARDS

from synthgen.core.files import TEMP_GLOB
from train.run.distributed import TRACE_ENV, Session, batches_on_every_rank, state_sha256
from train.run.jobs import TrainJob
from train.run.loop import train_run
from train.run.run_folder import RunError, TrainSettings, load_checkpoint

# 3 shards of 4 samples with DIR/models (a module-scoped fixture): 2 shards for one rank, 1 for the other.
dataset = test_train_run_folder.dataset

pytestmark = pytest.mark.slow

RANKS, BATCH = 2, 2
ROOT = Path(__file__).resolve().parents[1]


# Each rank trains --epochs 1, then the same run again with --epochs 2 (a resume), in one launch: the
# imports (most of the time on a CPU) are paid once. The driver starts the process group itself, so both
# runs use it (train.run.distributed.session leaves a caller's group running). The PPN has the crop rotation
# head (train.ppn.crop_rotation), whose forward runs inside the DDP-wrapped model's.
DRIVER = """
import sys
import torch.distributed as dist
from train.run.jobs import TrainJob
from train.run.run_folder import TrainSettings
from train.run.workflow import train_and_evaluate

data, out, batch = sys.argv[1], sys.argv[2], int(sys.argv[3])
dist.init_process_group("gloo")
for epochs in (1, 2):
    # the crop rotation head too: its parameters must be reduced and stay identical across ranks
    settings = TrainSettings(batch_size=batch, epochs=epochs, num_workers=0, augment=False, eval_points=200,
                             loss_points=100, shuffle_buffer=0, log_every=1,
                             method_options={"rotation_head": "crop", "crop_size": 32})
    job = TrainJob(data, out, settings=settings, device="cpu")
    train_and_evaluate(job, progress=False, log=lambda line: print(line, flush=True))
dist.destroy_process_group()
"""


def torchrun(data: Path, run: Path, trace: Path) -> subprocess.CompletedProcess:
    """`python -m torch.distributed.run --nproc_per_node RANKS` running DRIVER on every rank."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={RANKS}",
               "--no-python", sys.executable, "-c", DRIVER, str(data), str(run), str(BATCH)]  # fmt: skip
    env = {**os.environ, TRACE_ENV: str(trace), "OMP_NUM_THREADS": "1"}
    # Its own process group, so a hung run is killed with every rank, not only torchrun.
    proc = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        stdout, stderr = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        pytest.fail("torchrun did not finish in 240 s (ranks hung?):\n" + stdout[-3000:] + stderr[-3000:])
    done = subprocess.CompletedProcess(command, proc.returncode, stdout, stderr)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def records(trace: Path, rank: int) -> list[dict]:
    return [json.loads(line) for line in (trace / f"rank-{rank}.jsonl").read_text().splitlines()]


def final(trace: Path, rank: int) -> dict:
    return json.loads((trace / f"rank-{rank}.final.json").read_text())


def keys_by_epoch(trace: Path, rank: int) -> dict[int, set[str]]:
    out: dict[int, set[str]] = {}
    for r in records(trace, rank):
        if "keys" in r:
            out.setdefault(r["epoch"], set()).update(r["keys"])
    return out


def test_two_ranks_train_disjoint_samples_to_identical_weights_and_resume(dataset, tmp_path):
    run, trace = tmp_path / "run", tmp_path / "trace"
    planned = SHARDS * PER_SHARD // (BATCH * RANKS)  # 3 steps an epoch as planned; uneven shards give fewer
    done = torchrun(dataset, run, trace)

    steps = {rank: [r["step"] for r in records(trace, rank) if "keys" in r] for rank in range(RANKS)}
    assert steps[0] == steps[1] == list(range(2 * planned)), steps  # the ranks stepped together, then resumed
    assert f"resuming {run} at step {planned}" in done.stdout
    by_rank = [keys_by_epoch(trace, rank) for rank in range(RANKS)]
    assert set(by_rank[0]) == set(by_rank[1]) == {0, 1, 2}  # each epoch ended early: one shard on one rank
    for epoch in by_rank[0]:
        assert by_rank[0][epoch] and by_rank[1][epoch]
        assert not by_rank[0][epoch] & by_rank[1][epoch], epoch  # disjoint samples
    ends = [final(trace, rank) for rank in range(RANKS)]
    assert ends[0]["world_size"] == RANKS and ends[0]["step"] == ends[1]["step"] == 2 * planned
    assert ends[0]["state_sha256"] == ends[1]["state_sha256"]  # identical parameters (and buffers)
    saved = {rank: [r["step"] for r in records(trace, rank) if "saved" in r] for rank in range(RANKS)}
    assert planned in saved[0] and 2 * planned in saved[0] and saved[1] == []  # rank 0 alone checkpoints
    last = load_checkpoint(run / "checkpoints" / "last.pt")
    assert last["state"]["step"] == 2 * planned
    # the crop head (a new run's crop_schedule "constant") kept the base rate; the rest decayed
    groups = {g["name"]: g for g in last["optimiser"]["param_groups"]}
    assert set(groups) == {"ppn", "crop_head"} and groups["crop_head"]["schedule"] == "constant"
    assert groups["crop_head"]["lr"] == TrainSettings().lr > groups["ppn"]["lr"]
    assert not list(run.rglob(TEMP_GLOB))
    assert json.loads((run / "run.json").read_text())["world_size"] == RANKS
    # rank 0 alone writes TensorBoard events: one file per launch, each step once (train.run.tensorboard_log)
    assert len(list((run / "tensorboard").glob("events.out.tfevents.*"))) == 2
    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    assert [e.step for e in events.Scalars("train/loss")] == list(range(1, 2 * planned + 1))

    settings = TrainSettings(batch_size=BATCH, epochs=3, num_workers=0, augment=False, eval_points=200,
                             loss_points=100, shuffle_buffer=0, log_every=1)  # fmt: skip
    with pytest.raises(RunError, match=rf"trained on {RANKS} process\(es\), not 1; resume it with"):
        train_run(TrainJob(str(dataset), run, settings=settings), progress=False, log=lambda s: None)


def test_alone_every_rank_helper_is_a_no_op():
    alone = Session()
    assert not alone.distributed and alone.is_main and alone.device("cuda") == "cuda"
    assert alone.every_rank(True) and not alone.every_rank(False) and alone.any_rank(True)
    assert alone.broadcast_int(7) == 7 and alone.wrap(torch.nn.Linear(2, 2), torch.device("cpu")) is None
    assert list(batches_on_every_rank([1, 2, 3], alone)) == [1, 2, 3]
    assert Session(1, 2, 1).device("cuda") == "cuda:1"


def test_the_state_hash_changes_with_any_parameter_or_buffer():
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 1), torch.nn.BatchNorm2d(4))
    before = state_sha256(model)
    model[1].running_mean[0] += 1e-6
    assert state_sha256(model) != before


class _SignalsItselfWhileStarting:
    """An iterable whose iter() gets a Ctrl-C half-way, as a DataLoader starting its workers can."""

    def __init__(self) -> None:
        self.whole = False

    def __iter__(self):
        os.kill(os.getpid(), signal.SIGINT)
        self.whole = True  # reached only if the interrupt waited
        return iter([1, 2])


def test_a_ctrl_c_while_the_loader_starts_waits_until_its_iterator_is_whole():
    loader = _SignalsItselfWhileStarting()
    # Python's own Ctrl-C handler, whatever an earlier test left installed (a renderer test ignores SIGINT)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            next(batches_on_every_rank(loader, Session()))
        assert loader.whole
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is given back
    finally:
        signal.signal(signal.SIGINT, before)
